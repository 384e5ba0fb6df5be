"""Start the node graph as separate processes, without ROS launch (which pip cannot install).

Each node runs as its own ``python -m cvdsfm_ros.nodes.<node>`` process with parameters from
a ROS 2 parameter YAML file. Output lines are prefixed with the node's name; Ctrl-C (SIGINT)
and SIGTERM are forwarded to every node; when one node exits on its own, the others are stopped
and the launcher reports which one died.
"""

from __future__ import annotations

import logging
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, IO, List, Optional, Sequence

from cvdsfm_ros.resources import ros_environment

LOG = logging.getLogger(__name__)
GRAPH_NODES = ('tile_server', 'cross_view_prior', 'feature_matcher', 'mapper')


@dataclass
class NodeProcess:
    """One running node."""

    name: str
    popen: subprocess.Popen
    threads: List[threading.Thread] = field(default_factory=list)


def node_command(node: str, params_file: Optional[Path], extra: Sequence[str] = ()) -> List[str]:
    """Return the command line that starts one node."""
    cmd = [sys.executable, '-m', f'cvdsfm_ros.nodes.{node}', '--ros-args']
    if params_file is not None:
        cmd += ['--params-file', str(params_file)]
    for p in extra:
        cmd += ['-p', p]
    return cmd


def _pump(name: str, stream: IO[bytes], out: IO[str], width: int) -> None:
    for raw in iter(stream.readline, b''):
        line = raw.decode('utf-8', 'replace').rstrip('\n')
        out.write(f'[{name:<{width}}] {line}\n')
        out.flush()


class Launcher:
    """Run a set of nodes until Ctrl-C or until one of them exits."""

    def __init__(self, nodes: Sequence[str], params_file: Optional[Path],
                 node_args: Optional[Dict[str, List[str]]] = None,
                 out: IO[str] = sys.stdout) -> None:
        self.nodes = list(nodes)
        self.params_file = params_file
        self.node_args = node_args or {}
        self.out = out
        self.procs: List[NodeProcess] = []
        self._stopping = False

    def start(self) -> None:
        """Start every node."""
        env = ros_environment()
        width = max(len(n) for n in self.nodes)
        for name in self.nodes:
            cmd = node_command(name, self.params_file, self.node_args.get(name, ()))
            popen = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     start_new_session=True)
            proc = NodeProcess(name, popen)
            t = threading.Thread(target=_pump, args=(name, popen.stdout, self.out, width),
                                 daemon=True)
            t.start()
            proc.threads.append(t)
            self.procs.append(proc)
            LOG.info('started %s (pid %d)', name, popen.pid)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Send SIGINT to every node, then SIGTERM / SIGKILL to the ones still running."""
        self._stopping = True
        for sig, wait_s in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 3.0),
                            (signal.SIGKILL, 2.0)):
            alive = [p for p in self.procs if p.popen.poll() is None]
            if not alive:
                break
            for p in alive:
                try:
                    p.popen.send_signal(sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline and any(p.popen.poll() is None for p in alive):
                time.sleep(0.05)
        for p in self.procs:
            for t in p.threads:
                t.join(1.0)

    def wait(self, duration_s: Optional[float] = None) -> int:
        """Block until Ctrl-C, ``duration_s`` or a node's exit; return the exit status."""
        interrupted = threading.Event()
        previous = {}

        def _on_signal(signum: int, _frame: object) -> None:
            interrupted.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, _on_signal)
        start = time.monotonic()
        try:
            while not interrupted.is_set():
                for p in self.procs:
                    rc = p.popen.poll()
                    if rc is not None:
                        self.stop()
                        self.out.write(f'cvdsfm launch: node {p.name} exited with status {rc};'
                                       ' stopped the others\n')
                        return rc if rc != 0 else 1
                if duration_s is not None and time.monotonic() - start >= duration_s:
                    break
                interrupted.wait(0.1)
            self.stop()
            failed = [(p.name, p.popen.returncode) for p in self.procs
                      if p.popen.returncode not in (0, -signal.SIGINT)]
            if failed:
                names = ', '.join(f'{n} (status {rc})' for n, rc in failed)
                self.out.write(f'cvdsfm launch: nodes did not stop cleanly: {names}\n')
                return 1
            return 0
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
