"""Simulated hosts on one machine: Linux network namespaces on a bridge of their own.

``Hosts(['station', 'ground', 'drones'])`` creates one namespace per name, a bridge in the
first one and a veth pair from each other namespace to that bridge; host ``i`` gets the address
``10.231.<octet>.<i + 1>/24`` (the first on the bridge itself). Nothing else is touched: no
route, no address outside the namespaces, no traffic beyond them. Everything made is removed
by ``close()`` (also when set-up fails half way). Needs root (CAP_NET_ADMIN) and ``ip``.

    with Hosts(['sta', 'veh']) as hosts:
        hosts.popen('veh', [sys.executable, '-m', 'cvdsfm_ros.nodes.mapper'], env, log)
        hosts.link('veh', up=False)        # a link fault: the vehicle host drops off
        hosts.counters('veh')              # bytes and packets through its interface

Used by ``bench/multihost.py`` and ``test/test_multihost.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Dict, List, Optional, Sequence


class HostsError(RuntimeError):
    """The namespaces cannot be made here (no root, no ``ip``, a refused step)."""


def ip(*args: str) -> subprocess.CompletedProcess:
    """Run one ``ip`` command (bounded) and return its result."""
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=20)


def unavailable() -> str:
    """Return why namespaces cannot be made here, or '' when they can be tried."""
    if shutil.which('ip') is None:
        return 'the ip command (iproute2) is not installed'
    if os.geteuid() != 0:
        return 'network namespaces need root (CAP_NET_ADMIN)'
    return ''


class Hosts:
    """Namespaces ``names`` joined by a bridge in the first; see the module text."""

    def __init__(self, names: Sequence[str], tag: Optional[str] = None) -> None:
        why = unavailable()
        if why:
            raise HostsError(why)
        if len(names) < 2:
            raise ValueError('at least two hosts')
        self.tag = tag or f'{os.getpid() % 100000}'
        self.names = list(names)
        self.ns = {n: f'cvdsfm_{n}_{self.tag}' for n in self.names}
        octet = 10 + os.getpid() % 200
        self.addr = {n: f'10.231.{octet}.{i + 1}' for i, n in enumerate(self.names)}
        self.bridge = f'cvb{self.tag}'
        # veth per non-first host: (end in that host, end on the bridge)
        self.veth = {n: (f'cvh{i}_{self.tag}', f'cvb{i}_{self.tag}')
                     for i, n in enumerate(self.names) if i > 0}
        self._made: List[str] = []
        try:
            self._create()
        except BaseException:
            self.close()
            raise

    def _run(self, *args: str) -> None:
        r = ip(*args)
        if r.returncode != 0:
            raise HostsError(f'ip {" ".join(args)}: {r.stderr.strip()}')

    def _create(self) -> None:
        for n in self.names:
            self._run('netns', 'add', self.ns[n])
            self._made.append(self.ns[n])
        hub = self.ns[self.names[0]]
        self._run('-n', hub, 'link', 'add', self.bridge, 'type', 'bridge')
        self._run('-n', hub, 'addr', 'add', f'{self.addr[self.names[0]]}/24', 'dev',
                  self.bridge)
        self._run('-n', hub, 'link', 'set', self.bridge, 'up')
        for n, (own, hub_end) in self.veth.items():
            self._run('link', 'add', own, 'type', 'veth', 'peer', 'name', hub_end)
            self._run('link', 'set', own, 'netns', self.ns[n])
            self._run('link', 'set', hub_end, 'netns', hub)
            self._run('-n', hub, 'link', 'set', hub_end, 'master', self.bridge)
            self._run('-n', hub, 'link', 'set', hub_end, 'up')
            self._run('-n', self.ns[n], 'addr', 'add', f'{self.addr[n]}/24', 'dev', own)
            self._run('-n', self.ns[n], 'link', 'set', own, 'up')
        for n in self.names:
            self._run('-n', self.ns[n], 'link', 'set', 'lo', 'up')

    def peers(self, name: str) -> str:
        """Return ROS_STATIC_PEERS for a host: the other hosts' addresses."""
        return ';'.join(a for n, a in self.addr.items() if n != name)

    def command(self, name: str, cmd: Sequence[str]) -> List[str]:
        """Return ``cmd`` run inside host ``name``."""
        return ['ip', 'netns', 'exec', self.ns[name], *cmd]

    def popen(self, name: str, cmd: Sequence[str], env: Dict[str, str], log: Path,
              **kw) -> subprocess.Popen:
        """Start ``cmd`` inside host ``name`` (own process group), output to ``log``."""
        return subprocess.Popen(self.command(name, cmd), env=env, stdout=open(log, 'w'),
                                stderr=subprocess.STDOUT, start_new_session=True, **kw)

    def link(self, name: str, up: bool) -> None:
        """Take a non-first host's interface down (a link fault) or up again."""
        self._run('-n', self.ns[name], 'link', 'set', self.veth[name][0],
                  'up' if up else 'down')

    def counters(self, name: str) -> Dict[str, int]:
        """Return tx/rx bytes and packets of a non-first host's interface."""
        r = ip('-n', self.ns[name], '-s', '-j', 'link', 'show', 'dev', self.veth[name][0])
        if r.returncode != 0:
            raise HostsError(f'interface counters of {name}: {r.stderr.strip()}')
        stats = json.loads(r.stdout)[0]['stats64']
        return {'tx_bytes': int(stats['tx']['bytes']), 'rx_bytes': int(stats['rx']['bytes']),
                'tx_packets': int(stats['tx']['packets']),
                'rx_packets': int(stats['rx']['packets'])}

    def close(self) -> None:
        """Remove the namespaces (with the bridge and veth ends in them); idempotent."""
        for ns in reversed(self._made):
            ip('netns', 'delete', ns)
        for own, _ in self.veth.values():  # one left behind by a failed set-up
            if Path(f'/sys/class/net/{own}').exists():
                ip('link', 'delete', own)
        self._made = []

    def __enter__(self) -> 'Hosts':
        """Return the hosts."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Remove the hosts."""
        self.close()
