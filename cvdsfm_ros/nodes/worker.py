"""A bounded work queue served by one background thread, with a documented drop policy.

Heavy work (networks, estimation) must not run on the executor thread: callbacks only enqueue.
When frames arrive faster than they can be processed, ``drop_oldest`` discards the oldest
waiting frame (the freshest data wins: right for live localization), ``drop_newest`` refuses the
incoming one (every accepted frame is processed in order: right for replays at high rate).
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any, Callable, Deque, List, Optional


class BoundedWorker:
    """Run ``handler(item)`` on a background thread for items put into a bounded queue."""

    def __init__(self, handler: Callable[[Any], None], capacity: int,
                 drop_policy: str = 'drop_oldest',
                 on_error: Optional[Callable[[Any, BaseException], None]] = None) -> None:
        if drop_policy not in ('drop_oldest', 'drop_newest'):
            raise ValueError(f'unknown drop policy {drop_policy!r}')
        self.handler = handler
        self.capacity = int(capacity)
        self.drop_policy = drop_policy
        self.on_error = on_error
        self.queue: Deque[Any] = collections.deque()
        self.cond = threading.Condition()
        self.received = self.processed = self.dropped = self.failed = 0
        self.durations_s: Deque[float] = collections.deque(maxlen=50)
        self._stop = False
        self._busy = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def put(self, item: Any) -> bool:
        """Enqueue an item; return False when it (or an older one) was dropped."""
        with self.cond:
            self.received += 1
            kept = True
            if len(self.queue) >= self.capacity:
                self.dropped += 1
                if self.drop_policy == 'drop_newest':
                    return False
                self.queue.popleft()
                kept = False
            self.queue.append(item)
            self.cond.notify()
            return kept

    def depth(self) -> int:
        """Return the number of items waiting now."""
        with self.cond:
            return len(self.queue)

    def idle(self) -> bool:
        """Return True when nothing is waiting or running."""
        with self.cond:
            return not self.queue and not self._busy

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

    def _run(self) -> None:
        while True:
            with self.cond:
                while not self.queue and not self._stop:
                    self.cond.wait()
                if self._stop:
                    return
                item = self.queue.popleft()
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
