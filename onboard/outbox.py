"""The onboard outbox: the control loop hands messages over and never waits for the network.

A Zenoh ``put`` can block (a congested link, a slow subscriber, BLOCK congestion control
waits up to seconds before Zenoh closes the link), so no put runs on the loop thread. The loop
encodes each message and drops it into a lane; one publisher thread per lane sends it:

- **newest wins** (state, telemetry, each camera): a slot per key holds the newest payload; one
  not yet sent when the next arrives is replaced and counted (``superseded``). An old state is
  worth nothing once a newer one exists.
- **bounded queue** (statuses): answers to commands and onboard events must not be lost to a
  slow moment, so they queue (``STATUS_QUEUE`` deep). When it is full, a rejection makes room
  by dropping the oldest rejection; events and acceptances (mode changes, e-stop, task success)
  drop only when nothing else can go. Every drop is counted (``statuses_dropped``).

Lanes have their own threads so a stalled camera put cannot delay the state, and statuses
never wait behind a 50 kB frame. The threads are woken once per tick (``flush``), when the loop
is about to sleep. The state and status lanes run under SCHED_FIFO just below the loop when it
has real-time priority: at normal priority, beside a software-rendering browser, the state
stream stalled past the ground station's 0.5 s link-lost threshold. The camera lane stays at
normal priority: its waits inside Zenoh's puts of large frames to a congested peer, under
SCHED_FIFO, used the kernel's real-time budget the loop needs (a 41 ms loop stall with a slow
subscriber).

Which lane each topic uses, and why, is set next to the key definitions
(``flyinghand.shared.keys.DELIVERY``).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from flyinghand.shared.realtime import take_realtime_priority

STATUS_QUEUE = 256
"""Statuses waiting for the publisher: ~2.5 s of the worst rate onboard can produce."""

Put = Callable[[bytes], object]


@dataclass
class _Pending:
    payload: bytes
    important: bool


class Lane:
    """One publisher thread and the messages waiting for it."""

    def __init__(self, name: str, priority: int = 0) -> None:
        self.name = name
        self.priority = priority
        self._latest: dict[str, bytes] = {}  # key -> newest payload (newest-wins keys)
        self._queue: deque[tuple[str, _Pending]] = deque()  # queued keys, in order
        self._puts: dict[str, Put] = {}
        self._cond = threading.Condition()
        self._closed = False
        self.superseded = 0
        self.dropped = 0
        self.sent = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name=f"outbox-{name}", daemon=True)
        self._started = False

    def add_key(self, key: str, put: Put) -> None:
        self._puts[key] = put

    def start(self) -> None:
        if not self._started:
            self._started = True
            self._thread.start()

    def offer_latest(self, key: str, payload: bytes) -> None:
        with self._cond:
            if key in self._latest:
                self.superseded += 1
            self._latest[key] = payload

    def enqueue(self, key: str, payload: bytes, *, important: bool) -> None:
        with self._cond:
            if len(self._queue) >= STATUS_QUEUE and not self._make_room(important):
                self.dropped += 1
                return
            self._queue.append((key, _Pending(payload, important)))

    def flush(self) -> None:
        """Wake the publisher for what was handed over since the last flush."""
        with self._cond:
            if self._queue or self._latest:
                self._cond.notify()

    def _make_room(self, important: bool) -> bool:
        # The oldest rejection goes first; an important message may also push out the oldest
        # important one, an unimportant one may not.
        for i, (_, p) in enumerate(self._queue):
            if not p.important:
                del self._queue[i]
                self.dropped += 1
                return True
        if important:
            self._queue.popleft()
            self.dropped += 1
            return True
        return False

    def _next(self) -> tuple[str, bytes] | None:
        with self._cond:
            while not self._closed and not self._queue and not self._latest:
                self._cond.wait()
            if self._queue:
                key, p = self._queue.popleft()
                return key, p.payload
            if self._latest:
                key = next(iter(self._latest))
                return key, self._latest.pop(key)
            return None  # closed and empty

    def _run(self) -> None:
        if self.priority > 0:
            take_realtime_priority(self.priority, f"outbox {self.name} publisher")
        while (item := self._next()) is not None:
            key, payload = item
            try:
                self._puts[key](payload)
                self.sent += 1
            except Exception:  # a closed session while shutting down: nothing left to tell
                self.errors += 1

    def close(self, timeout: float = 2.0) -> None:
        """Send what is waiting (for up to ``timeout``), then stop the thread."""
        with self._cond:
            self._closed = True
            self._cond.notify()
        if self._started:
            self._thread.join(timeout)


class Outbox:
    """Lanes by name; the loop calls ``offer`` / ``enqueue`` and returns at once."""

    def __init__(self, *, priority: int = 0) -> None:
        """``priority``: SCHED_FIFO priority of the publisher threads (0: normal scheduling)."""
        self.priority = priority
        self._lanes: dict[str, Lane] = {}
        self._lane_of: dict[str, Lane] = {}

    def add(self, key: str, lane: str, put: Put, *, realtime: bool = True) -> None:
        """``realtime``: the lane's thread takes the outbox's priority (else normal)."""
        ln = self._lanes.get(lane)
        if ln is None:
            ln = self._lanes[lane] = Lane(lane, self.priority if realtime else 0)
        ln.add_key(key, put)
        self._lane_of[key] = ln

    def start(self) -> None:
        for ln in self._lanes.values():
            ln.start()

    def __contains__(self, key: str) -> bool:
        return key in self._lane_of

    def offer(self, key: str, payload: bytes) -> None:
        """Newest wins: replaces this key's payload if the publisher has not sent it yet."""
        self._lane_of[key].offer_latest(key, payload)

    def enqueue(self, key: str, payload: bytes, *, important: bool) -> None:
        """Queued in order; ``important`` ones are the last to be dropped when it is full."""
        self._lane_of[key].enqueue(key, payload, important=important)

    def flush(self) -> None:
        """Wake the publishers (the loop calls this once a tick, before it sleeps)."""
        for ln in self._lanes.values():
            ln.flush()

    @property
    def superseded(self) -> int:
        return sum(ln.superseded for ln in self._lanes.values())

    @property
    def dropped(self) -> int:
        return sum(ln.dropped for ln in self._lanes.values())

    def close(self) -> None:
        for ln in self._lanes.values():
            ln.close()
        self._lanes.clear()
        self._lane_of.clear()
