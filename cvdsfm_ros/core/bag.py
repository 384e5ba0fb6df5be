"""Read and write rosbag2 bags (sqlite3 and MCAP) as raw CDR and schedule their replay.

ROS-free: the ``rosbags`` library does the storage work, nothing here deserializes a
message. The player node and the ``cvdsfm play`` / ``cvdsfm record`` commands are thin
wrappers around :class:`BagReader`, :func:`play` and :class:`BagWriter`.
"""

from __future__ import annotations

import logging
import re
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Dict, Iterator, List, NamedTuple, Optional, Protocol, Sequence, Tuple

logger = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000


class BagError(Exception):
    """A bag is missing, truncated, corrupt, of unknown storage or cannot be used as asked."""


@dataclass(frozen=True)
class PlayConfig:
    """How to replay a bag."""

    rate: float = field(default=1.0, metadata={
        'help': 'playback speed factor (2.0 = twice as fast)', 'min': 1e-3, 'max': 1e6})
    loop: bool = field(default=False, metadata={'help': 'replay the bag again and again'})
    start_offset_s: float = field(default=0.0, metadata={
        'help': 'start this many seconds (bag time) after the bag start', 'min': 0.0})
    topics: Tuple[str, ...] = field(default=(), metadata={
        'help': 'topics to play (exact names or regexes); empty = all'})
    exclude: Tuple[str, ...] = field(default=(), metadata={
        'help': 'topics not to play (exact names or regexes)'})
    remap: Tuple[str, ...] = field(default=(), metadata={
        'help': "topic remappings 'old:=new'"})
    clock: bool = field(default=False, metadata={'help': 'publish the bag time on /clock'})
    clock_rate_hz: float = field(default=100.0, metadata={
        'help': '/clock publishing rate between messages', 'min': 1.0, 'max': 10000.0})
    loop_pause_s: float = field(default=0.0, metadata={
        'help': 'wall-clock pause between two loops', 'min': 0.0})
    min_loop_period_s: float = field(default=0.01, metadata={
        'help': 'shortest wall-clock loop period (guards one-message bags)', 'min': 0.0})
    progress_rate_hz: float = field(default=5.0, metadata={
        'help': 'how often the progress callback runs', 'min': 0.1, 'max': 100.0})


class BagTopic(NamedTuple):
    """One topic of a bag."""

    name: str
    msgtype: str
    message_count: int
    latched: bool


class BagMessage(NamedTuple):
    """One raw message read from a bag."""

    topic: str
    msgtype: str
    stamp_ns: int
    data: bytes


def _wrap(path: Path, err: BaseException) -> BagError:
    """Turn a storage-layer error into a one-line :class:`BagError`."""
    text = ' '.join(str(err).split()) or type(err).__name__
    return BagError(f'cannot read bag {str(path)!r}: {text}')


class BagReader:
    """A rosbag2 directory, a bare ``.mcap`` or a bare ``.db3`` file, read as raw CDR."""

    def __init__(self, path: str | Path) -> None:
        """Open the bag at ``path``; raise :class:`BagError` when it cannot be read."""
        from rosbags.rosbag2 import Reader

        self.path = Path(path)
        if not self.path.exists():
            raise BagError(f'bag not found: {str(self.path)!r}')
        if self.path.is_dir() and not (self.path / 'metadata.yaml').exists():
            raise BagError(f'{str(self.path)!r} is a directory without metadata.yaml, '
                           'not a rosbag2 bag')
        if not self.path.is_dir() and self.path.suffix not in ('.mcap', '.db3'):
            raise BagError(f'unknown bag storage for {str(self.path)!r}: expected a rosbag2 '
                           'directory, a .mcap or a .db3 file')
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as e:  # the storage layer raises many kinds; report them as one
            raise _wrap(self.path, e) from e
        self._connections = list(self._reader.connections)

    def close(self) -> None:
        """Close the storage files."""
        if self._reader.is_open:
            self._reader.close()

    def __enter__(self) -> 'BagReader':
        """Use as a context manager."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close on leaving the context."""
        self.close()

    @property
    def start_ns(self) -> int:
        """Stamp of the first message."""
        return int(self._reader.start_time)

    @property
    def end_ns(self) -> int:
        """Stamp of the last message."""
        return int(self._reader.end_time) - 1 if self.message_count else self.start_ns

    @property
    def message_count(self) -> int:
        """Number of messages in the bag."""
        return int(self._reader.message_count)

    @property
    def topics(self) -> List[BagTopic]:
        """The bag's topics, sorted by name."""
        out: Dict[str, BagTopic] = {}
        for c in self._connections:
            latched = any(q.durability.name == 'TRANSIENT_LOCAL'
                          for q in getattr(c.ext, 'offered_qos_profiles', ()) or ())
            prev = out.get(c.topic)
            count = c.msgcount + (prev.message_count if prev else 0)
            latched = latched or bool(prev and prev.latched)
            out[c.topic] = BagTopic(c.topic, c.msgtype, count, latched)
        return [out[k] for k in sorted(out)]

    def messages(self, topics: Optional[Sequence[str]] = None,
                 start_ns: Optional[int] = None,
                 check_count: bool = True) -> Iterator[BagMessage]:
        """Yield raw messages in stamp order, optionally only ``topics`` and from ``start_ns``.

        With ``check_count`` a full pass that yields fewer messages than the bag's index
        announces raises :class:`BagError` (a truncated bag).
        """
        wanted = set(topics) if topics is not None else None
        conns = [c for c in self._connections if wanted is None or c.topic in wanted]
        if not conns:
            return
        expected = sum(c.msgcount for c in conns)
        n = 0
        try:
            for conn, stamp, data in self._reader.messages(conns, start=start_ns):
                n += 1
                yield BagMessage(conn.topic, conn.msgtype, int(stamp), bytes(data))
        except Exception as e:  # corrupt chunk, malformed database, short read ...
            raise _wrap(self.path, e) from e
        if check_count and (start_ns is None or start_ns <= self.start_ns) and n < expected:
            raise BagError(f'bag {str(self.path)!r} is truncated: its index lists {expected} '
                           f'messages, only {n} could be read')


def _is_regex(pattern: str) -> bool:
    """Whether ``pattern`` contains regex syntax (a plain topic name has none)."""
    return re.escape(pattern).replace('\\/', '/') != pattern


def make_topic_filter(include: Sequence[str] = (),
                      exclude: Sequence[str] = ()) -> Callable[[str], bool]:
    """Return ``f(topic) -> bool``; each pattern is an exact topic name or a full-match regex."""
    def compile_all(patterns: Sequence[str]) -> List[Callable[[str], bool]]:
        out: List[Callable[[str], bool]] = []
        for p in patterns:
            if not p:
                raise BagError('empty topic pattern')
            if not _is_regex(p):
                out.append(lambda t, p=p: t == p)
                continue
            try:
                rx = re.compile(p)
            except re.error as e:
                raise BagError(f'invalid topic regex {p!r}: {e}') from None
            out.append(lambda t, p=p, rx=rx: t == p or rx.fullmatch(t) is not None)
        return out

    inc, exc = compile_all(include), compile_all(exclude)

    def accept(topic: str) -> bool:
        if inc and not any(m(topic) for m in inc):
            return False
        return not any(m(topic) for m in exc)
    return accept


_TOPIC_RX = re.compile(r'^~?/?[A-Za-z_{][A-Za-z0-9_/{}~]*$')


def parse_remaps(items: Sequence[str]) -> Dict[str, str]:
    """Parse ``'old:=new'`` strings into a dict; raise :class:`BagError` on bad syntax."""
    out: Dict[str, str] = {}
    for item in items:
        old, sep, new = item.partition(':=')
        old, new = old.strip(), new.strip()
        if not sep or not _TOPIC_RX.match(old) or not _TOPIC_RX.match(new):
            raise BagError(f"bad remapping {item!r}: expected 'old_topic:=new_topic'")
        if old in out:
            raise BagError(f'topic {old!r} remapped twice')
        out[old] = new
    return out


@dataclass(frozen=True)
class Schedule:
    """Maps bag stamps to wall-clock seconds since playback start, and back."""

    first_ns: int
    last_ns: int
    rate: float
    loop: bool = False
    loop_pause_s: float = 0.0
    min_loop_period_s: float = 0.0

    @classmethod
    def for_bag(cls, start_ns: int, end_ns: int, config: PlayConfig) -> 'Schedule':
        """Schedule a bag spanning ``[start_ns, end_ns]`` under ``config``."""
        first = start_ns + int(round(config.start_offset_s * NS_PER_S))
        if first > end_ns:
            raise BagError(f'start offset {config.start_offset_s:.3f} s is past the end of the '
                           f'bag ({(end_ns - start_ns) / NS_PER_S:.3f} s long)')
        return cls(first, end_ns, config.rate, config.loop, config.loop_pause_s,
                   config.min_loop_period_s)

    @property
    def span_s(self) -> float:
        """Bag time played per pass, seconds."""
        return (self.last_ns - self.first_ns) / NS_PER_S

    @property
    def period_s(self) -> float:
        """Wall-clock length of one pass including the loop pause."""
        return max(self.span_s / self.rate + self.loop_pause_s, self.min_loop_period_s)

    def wall_s(self, stamp_ns: int, iteration: int = 0) -> float:
        """Wall-clock seconds since start at which the message ``stamp_ns`` is due."""
        return iteration * self.period_s + (stamp_ns - self.first_ns) / NS_PER_S / self.rate

    def bag_time_ns(self, wall_s: float) -> int:
        """Bag time that corresponds to ``wall_s`` seconds after start (for /clock)."""
        if self.loop and self.period_s > 0:
            wall_s = wall_s % self.period_s
        offset_ns = int(min(wall_s * self.rate, self.span_s) * NS_PER_S)
        return self.first_ns + max(offset_ns, 0)


@dataclass
class PlaybackStats:
    """Counters of a playback."""

    messages: int = 0
    bytes: int = 0
    wall_s: float = 0.0
    iteration: int = 0
    bag_time_s: float = 0.0
    duration_s: float = 0.0
    done: bool = False


class PlaybackSink(Protocol):
    """Where :func:`play` sends messages (the ROS node implements it)."""

    def publish(self, topic: str, msgtype: str, data: bytes) -> None:
        """Publish one raw CDR message on its (already remapped) topic."""

    def clock(self, stamp_ns: int) -> None:
        """Publish the current bag time."""

    def progress(self, stats: PlaybackStats) -> None:
        """Report the counters; called at most ``progress_rate_hz`` times a second."""


def format_progress(stats: PlaybackStats) -> str:
    """Format one progress line: bag time / duration, messages, message rate, throughput."""
    rate = stats.messages / stats.wall_s if stats.wall_s > 0 else 0.0
    mbs = stats.bytes / stats.wall_s / 1e6 if stats.wall_s > 0 else 0.0
    loop = f' loop {stats.iteration + 1}' if stats.iteration else ''
    return (f'{stats.bag_time_s:8.2f}/{stats.duration_s:.2f} s{loop}  '
            f'{stats.messages} msgs  {rate:.1f} msg/s  {mbs:.1f} MB/s')


def play(reader: BagReader, config: PlayConfig, sink: PlaybackSink,
         stop: Optional[threading.Event] = None,
         now: Callable[[], float] = time.monotonic) -> PlaybackStats:
    """Replay ``reader``'s messages into ``sink`` on schedule until done or ``stop`` is set.

    Topics are filtered by ``config.topics`` / ``config.exclude`` (on the recorded names)
    and then renamed by ``config.remap``. Returns the final counters.
    """
    stop = stop or threading.Event()
    accept = make_topic_filter(config.topics, config.exclude)
    remap = parse_remaps(config.remap)
    topics = [t.name for t in reader.topics if accept(t.name)]
    stats = PlaybackStats()
    if not topics or reader.message_count == 0:
        logger.warning('nothing to play: no message matches the topic selection')
        stats.done = True
        sink.progress(stats)
        return stats
    sched = Schedule.for_bag(reader.start_ns, reader.end_ns, config)
    stats.duration_s = sched.span_s
    renamed = {t: remap.get(t, t) for t in topics}
    clock_dt = 1.0 / config.clock_rate_hz
    progress_dt = 1.0 / config.progress_rate_hz
    t0 = now()
    next_clock = next_progress = 0.0

    def tick(elapsed: float, bag_ns: Optional[int] = None) -> None:
        nonlocal next_clock, next_progress
        if config.clock and elapsed >= next_clock:
            sink.clock(sched.bag_time_ns(elapsed) if bag_ns is None else bag_ns)
            next_clock = elapsed + clock_dt
        if elapsed >= next_progress:
            stats.wall_s = elapsed
            sink.progress(stats)
            next_progress = elapsed + progress_dt

    iteration = 0
    while not stop.is_set():
        stats.iteration = iteration
        for msg in reader.messages(topics, start_ns=sched.first_ns):
            due = sched.wall_s(msg.stamp_ns, iteration)
            while True:
                elapsed = now() - t0
                if elapsed >= due or stop.is_set():
                    break
                wait = due - elapsed
                if config.clock:
                    wait = min(wait, max(next_clock - elapsed, 0.0))
                stop.wait(min(wait, progress_dt))
                tick(now() - t0)
            if stop.is_set():
                break
            elapsed = now() - t0
            tick(elapsed, msg.stamp_ns)
            sink.publish(renamed[msg.topic], msg.msgtype, msg.data)
            stats.messages += 1
            stats.bytes += len(msg.data)
            stats.bag_time_s = (msg.stamp_ns - sched.first_ns) / NS_PER_S
        if not config.loop or stop.is_set():
            break
        iteration += 1
        # Wait out the rest of the pass (loop pause, minimum period) before starting again.
        while not stop.is_set() and now() - t0 < iteration * sched.period_s:
            stop.wait(min(iteration * sched.period_s - (now() - t0), progress_dt))
            tick(now() - t0)
    stats.wall_s = now() - t0
    stats.done = True
    sink.progress(stats)
    return stats


def load_typestore(msg_dirs: Sequence[Tuple[str, Path]] = ()) -> object:
    """Return a rosbags Jazzy typestore plus the ``*.msg`` files of each ``(package, folder)``."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    for pkg, d in msg_dirs:
        types: Dict[str, object] = {}
        for f in sorted(Path(d).glob('*.msg')):
            types.update(get_types_from_msg(f.read_text(), f'{pkg}/msg/{f.stem}'))
        if types:
            try:
                store.register(types)
            except Exception as e:  # conflicting or unresolvable definitions
                raise BagError(f'cannot register the messages of {str(d)!r}: {e}') from e
    return store


def register_from_share(store: object, msgtype: str, prefixes: Sequence[Path]) -> bool:
    """Register ``msgtype`` (and its dependencies) from ``<prefix>/share/<pkg>/msg/*.msg``.

    Returns whether the type is known to ``store`` afterwards.
    """
    from rosbags.typesys import get_types_from_msg

    pending = [msgtype]
    seen = set()
    while pending:
        name = pending.pop()
        if name in store.fielddefs or name in seen:
            continue
        seen.add(name)
        pkg, _, typ = name.split('/')
        src = next((p / 'share' / pkg / 'msg' / f'{typ}.msg' for p in prefixes
                    if (p / 'share' / pkg / 'msg' / f'{typ}.msg').exists()), None)
        if src is None:
            return False
        types = get_types_from_msg(src.read_text(), name)
        for _, fields in types.values():
            for _, desc in fields:
                pending.extend(_referenced_types(desc))
        try:
            store.register(types)
        except Exception as e:  # rosbags refuses conflicting or unresolvable definitions
            logger.warning('cannot register %s: %s', name, e)
            return False
    return msgtype in store.fielddefs


def _referenced_types(desc: object) -> Iterator[str]:
    """Message type names a rosbags field description refers to."""
    if isinstance(desc, tuple):
        for item in desc:
            if isinstance(item, str) and item.count('/') == 2:
                yield item
            elif isinstance(item, tuple):
                yield from _referenced_types(item)


class BagWriter:
    """Write raw CDR messages to an MCAP or sqlite3 rosbag2 with rosbags' Writer.

    ``path`` ending in ``.mcap`` gives one bare MCAP file; any other path a rosbag2
    directory (``storage`` 'mcap' or 'sqlite3').
    """

    def __init__(self, path: str | Path, store: object, storage: str = 'mcap') -> None:
        """Create the bag; raise :class:`BagError` if it exists or cannot be created."""
        from rosbags.rosbag2 import StoragePlugin, Writer

        self.path = Path(path)
        self.store = store
        if storage not in ('mcap', 'sqlite3'):
            raise BagError(f'unknown storage {storage!r}: expected mcap or sqlite3')
        if self.path.exists():
            raise BagError(f'{str(self.path)!r} exists already, not overwriting')
        self._single = self.path.suffix == '.mcap'
        if self._single and storage != 'mcap':
            raise BagError(f'{str(self.path)!r} ends in .mcap but storage is {storage}')
        self._dir = (self.path.with_name(f'.{self.path.stem}.partial')
                     if self._single else self.path)
        if self._dir.exists():
            raise BagError(f'{str(self._dir)!r} exists already (a crashed recording?)')
        plugin = StoragePlugin.MCAP if storage == 'mcap' else StoragePlugin.SQLITE3
        try:
            self._writer = Writer(self._dir, version=9, storage_plugin=plugin)
            self._writer.open()
        except Exception as e:
            raise BagError(f'cannot create bag {str(self.path)!r}: {e}') from e
        self._conns: Dict[str, object] = {}
        self.counts: Dict[str, int] = {}

    def add_topic(self, topic: str, msgtype: str, qos: Sequence[object] = ()) -> None:
        """Declare ``topic`` of ``msgtype`` (must be known to the typestore)."""
        if msgtype not in self.store.fielddefs:
            raise BagError(f'message type {msgtype!r} of {topic!r} is unknown (no .msg found)')
        self._conns[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self.store, offered_qos_profiles=list(qos))
        self.counts[topic] = 0

    def write(self, topic: str, stamp_ns: int, data: bytes) -> None:
        """Append one raw message."""
        self._writer.write(self._conns[topic], stamp_ns, data)
        self.counts[topic] += 1

    def close(self) -> Path:
        """Finish the bag and return its path."""
        self._writer.close()
        if self._single:
            inner = self._dir / f'{self._dir.name}.mcap'
            shutil.move(str(inner), str(self.path))
            shutil.rmtree(self._dir)
        return self.path
