"""Bounded work queues, one per stream, served fairly by one background thread.

Heavy work (networks, estimation) must not run on the executor thread: callbacks only enqueue.
Each stream (a vehicle) has its own queue of ``capacity`` items and the worker takes them in
turn, so a flood on one stream cannot starve another. When frames arrive faster than they can be
processed, ``drop_oldest`` discards the stream's oldest waiting frame (the freshest data wins:
right for live localization), ``drop_newest`` refuses the incoming one (every accepted frame is
processed in order: right for replays at high rate). Drops are counted per stream.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any, Callable, Deque, Dict, List, Optional


class BoundedWorker:
    """Run ``handler(item)`` on a background thread for items put into bounded queues."""

    def __init__(self, handler: Callable[[Any], None], capacity: int,
                 drop_policy: str = 'drop_oldest',
                 on_error: Optional[Callable[[Any, BaseException], None]] = None) -> None:
        if drop_policy not in ('drop_oldest', 'drop_newest'):
            raise ValueError(f'unknown drop policy {drop_policy!r}')
        self.handler = handler
        self.capacity = int(capacity)
        self.drop_policy = drop_policy
        self.on_error = on_error
        self.queues: Dict[str, Deque[Any]] = collections.OrderedDict()
        self.cond = threading.Condition()
        self.received = self.processed = self.dropped = self.failed = 0
        self.dropped_by_stream: Dict[str, int] = collections.Counter()
        self.durations_s: Deque[float] = collections.deque(maxlen=50)
        self._stop = False
        self._busy = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def put(self, item: Any, stream: str = '') -> bool:
        """Enqueue an item of one stream; return False when it (or an older one) was dropped."""
        with self.cond:
            self.received += 1
            queue = self.queues.setdefault(stream, collections.deque())
            kept = True
            if len(queue) >= self.capacity:
                self.dropped += 1
                self.dropped_by_stream[stream] += 1
                if self.drop_policy == 'drop_newest':
                    return False
                queue.popleft()
                kept = False
            queue.append(item)
            self.cond.notify()
            return kept

    def depth(self) -> int:
        """Return the number of items waiting now, all streams together."""
        with self.cond:
            return sum(len(q) for q in self.queues.values())

    def idle(self) -> bool:
        """Return True when nothing is waiting or running."""
        with self.cond:
            return not any(self.queues.values()) and not self._busy

    def median_duration_s(self) -> float:
        """Return the median handler time over the last items (NaN before the first)."""
        d: List[float] = sorted(self.durations_s)
        return d[len(d) // 2] if d else float('nan')

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread after the item in progress."""
        with self.cond:
            self._stop = True
            self.cond.notify_all()
        self.thread.join(timeout_s)

    def _next(self) -> Any:
        """Pop the oldest item of the next non-empty stream in turn (call with the lock)."""
        for stream, queue in self.queues.items():
            if queue:
                item = queue.popleft()
                self.queues.move_to_end(stream)  # the others go first next time
                return item
        raise IndexError('no item waiting')

    def _run(self) -> None:
        while True:
            with self.cond:
                while not any(self.queues.values()) and not self._stop:
                    self.cond.wait()
                if self._stop:
                    return
                item = self._next()
                self._busy = True
            t0 = time.perf_counter()
            try:
                self.handler(item)
                self.processed += 1
            except Exception as e:  # noqa: BLE001 - a bad item must not stop the worker
                self.failed += 1
                if self.on_error is not None:
                    self.on_error(item, e)
            finally:
                self.durations_s.append(time.perf_counter() - t0)
                with self.cond:
                    self._busy = False
