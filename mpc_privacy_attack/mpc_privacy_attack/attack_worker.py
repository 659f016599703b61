"""A bounded queue and one worker thread for the eavesdropper's attack updates (issue 17).

The eavesdropper's subscription callbacks only hand their message to :class:`AttackWorker`
(:meth:`AttackWorker.submit`, a few microseconds), so an attack update that costs more than a
solve (Theorem 5 or 6 at N = 20, an exact-spectrum attack at a new key) never holds up the
executor that also runs the plant, the proxy and the cloud in ``mpc-privacy session``. The worker
runs the updates in arrival order on its own thread.

The queue is bounded: a stream item (an instance or an answer) that finds the queue full is
skipped and counted per topic (:attr:`AttackWorker.skipped`); a key item (a structure or a
handshake, ``keep=True``) is never skipped, it takes the place of the newest queued stream item
instead (counted the same way). Only key items can therefore take the queue beyond its capacity,
and only while no stream item is left to give way (one per key, which the cloud receives as well).

Python runs one thread at a time (the GIL): while the worker computes in Python, a thread that
wants to run (the executor's, for the next message of the loop) waits until the interpreter's
switch interval (5 ms by default) forces a hand-over. With the default, a worker thread made the
session's step *slower* than attacking in the callbacks (N = 20, DAQP: 8.4 ms against 4.1 ms
inline, 2.4 ms without eavesdropper); the worker therefore lowers the process's switch interval
to :data:`SWITCH_INTERVAL` (2.6–2.8 ms in the same comparison; README, issue 17). A process of its
own (``ros2 run … eavesdropper``) takes the GIL out of the picture altogether.

No rclpy here: the node (:mod:`mpc_privacy_attack.eavesdropper_node`) wires it to its subscriptions.
"""

from __future__ import annotations

import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

#: Default capacity (stream items waiting): at one instance and one answer per step, 2,000
#: steps of backlog, far more than a Theorem 5/6 update ever falls behind at the horizons used
#: here (their cost is below a step's period), so a healthy session skips nothing.
DEFAULT_CAPACITY = 4000


#: Longest time (s) a thread may hold the GIL while another waits for it, once a worker runs
#: (:func:`sys.setswitchinterval`; never raised, only lowered). Measured 0.1 ms and 0.5 ms alike
#: against 5 ms (README, issue 17); the smaller one is kept.
SWITCH_INTERVAL = 1e-4


@dataclass
class _Item:
    topic: str
    handler: Callable[[Any], None]
    msg: Any
    keep: bool


class AttackWorker:
    """One daemon thread that runs submitted ``handler(msg)`` calls in order, from a bounded queue.

    Parameters
    ----------
    capacity:
        Most stream items waiting at once (``>= 1``).
    on_error:
        Called on the worker thread with ``(topic, exception)`` when a handler raises; the
        exception is counted in :attr:`errors` too and never ends the worker.
    name:
        The thread's name.
    """

    def __init__(self, capacity: int = DEFAULT_CAPACITY,
                 on_error: Callable[[str, BaseException], None] | None = None, *,
                 name: str = "attack-worker") -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be at least 1, got {capacity}")
        self.capacity = int(capacity)
        self._on_error = on_error
        self._items: deque[_Item] = deque()
        self._cond = threading.Condition()
        self._running = False  # a handler is executing
        self._closed = False
        #: Stream items skipped because the queue was full, per topic.
        self.skipped: Counter[str] = Counter()
        #: Exceptions the handlers raised, per ``(topic, exception type name)``.
        self.errors: Counter[tuple[str, str]] = Counter()
        #: Handlers run so far (with or without an exception).
        self.processed = 0
        #: Most items ever waiting at once.
        self.high_water = 0
        #: Seconds the handlers took in total (the attack work taken off the executor).
        self.busy_seconds = 0.0
        if sys.getswitchinterval() > SWITCH_INTERVAL:
            sys.setswitchinterval(SWITCH_INTERVAL)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    # -- producer side (the executor's thread) ----------------------------------------
    def submit(self, topic: str, handler: Callable[[Any], None], msg: Any, *, keep: bool = False) -> bool:
        """Queue ``handler(msg)``; return ``False`` if it was skipped (queue full, stream item).

        Never blocks beyond the queue's lock. After :meth:`close` nothing is queued (``False``).
        """
        with self._cond:
            if self._closed:
                return False
            streamed = sum(1 for it in self._items if not it.keep) if keep else 0
            if not keep and len(self._items) >= self.capacity:
                self.skipped[topic] += 1
                return False
            if keep and len(self._items) >= self.capacity and streamed:
                for i in range(len(self._items) - 1, -1, -1):  # the newest stream item gives way
                    if not self._items[i].keep:
                        self.skipped[self._items[i].topic] += 1
                        del self._items[i]
                        break
            self._items.append(_Item(topic, handler, msg, keep))
            self.high_water = max(self.high_water, len(self._items))
            self._cond.notify_all()
            return True

    @property
    def pending(self) -> int:
        """Items waiting (not counting one being run)."""
        with self._cond:
            return len(self._items)

    @property
    def busy(self) -> bool:
        """Is an item waiting or being run?"""
        with self._cond:
            return bool(self._items) or self._running

    def drain(self, timeout: float) -> bool:
        """Wait until every queued item has run (or ``timeout`` seconds passed); return whether it has."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._items or self._running:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True

    def close(self, timeout: float = 5.0) -> None:
        """Stop taking items, drop what still waits (counted in :attr:`skipped`), join the thread.

        The item being run finishes first (at most ``timeout`` seconds are waited for it).
        Idempotent.
        """
        with self._cond:
            if not self._closed:
                self._closed = True
                for it in self._items:
                    self.skipped[it.topic] += 1
                self._items.clear()
            self._cond.notify_all()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    # -- consumer side (the worker thread) --------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._items and not self._closed:
                    self._cond.wait()
                if self._closed:
                    self._running = False
                    self._cond.notify_all()
                    return
                item = self._items.popleft()
                self._running = True
            t0 = time.perf_counter()
            try:
                item.handler(item.msg)
            except Exception as exc:  # the worker must survive any message: counted and reported
                self.errors[(item.topic, type(exc).__name__)] += 1
                if self._on_error is not None:
                    try:
                        self._on_error(item.topic, exc)
                    except Exception:  # a failing reporter must not end the worker either: counted
                        self.errors[(item.topic, "on_error")] += 1
            finally:
                with self._cond:
                    self.busy_seconds += time.perf_counter() - t0
                    self.processed += 1
                    self._running = False
                    self._cond.notify_all()
