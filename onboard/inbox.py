"""The onboard inbox: commands from the ground, held for the loop with bounded cost.

Zenoh puts each received command into a ring per key (``RingChannel``, in Zenoh's own Rust
threads): no Python runs per sample, so a flood of 100,000 payloads a second never takes the
interpreter lock from the loop. A full ring drops its oldest payload. Each tick the loop takes
at most ``capacity`` payloads per key (``drain``), so its work per tick is bounded whatever
arrives; payloads over ``MAX_COMMAND_BYTES`` are counted and dropped before anything reads them.

In-process pilots (tests, demo generation, benches) ``submit`` to the same per-key bound.

``RejectionLimiter`` keeps the answers bounded too: one rejection status (and log line) per
(key, code) per period, carrying the count of the ones suppressed since.
"""

from __future__ import annotations

from collections import deque

import zenoh
from flyinghand.shared.messages import MAX_COMMAND_BYTES

TARGET_CAPACITY = 64
"""EE targets a tick takes at most: 0.64 s of a 100 Hz stream, far more than any sender makes
between two ticks."""
MODE_CAPACITY = 16
"""Mode commands a tick takes at most (in order)."""
REJECTION_PERIOD_S = 0.5
"""One rejection status per (key, code) per this period."""


class Inbox:
    def __init__(self, capacities: dict[str, int]) -> None:
        """``capacities``: key expression -> payloads a tick takes at most from that key."""
        self.capacities = dict(capacities)
        self._local: dict[str, deque[bytes]] = {k: deque() for k in capacities}
        self._subs: dict[str, zenoh.Subscriber] = {}
        self.overflows = 0
        """Times a key's ring was found full (payloads lost before the tick saw them)."""
        self.shed = 0
        """In-process submissions dropped because a key's queue was full."""
        self.oversize = 0
        """Payloads over MAX_COMMAND_BYTES, dropped unread."""

    def attach(self, session: zenoh.Session) -> None:
        """Subscribe to every command key, into a ring as deep as its per-tick capacity."""
        for key, cap in self.capacities.items():
            self._subs[key] = session.declare_subscriber(key, zenoh.handlers.RingChannel(cap))

    def submit(self, key: str, payload: bytes) -> None:
        """Queue a raw payload as if received on ``key`` (the oldest goes when full)."""
        q = self._local.get(key)
        if q is None:
            raise KeyError(f"{key!r} is not a command key ({', '.join(self._local)})")
        if len(q) >= self.capacities[key]:
            q.popleft()
            self.shed += 1
        q.append(payload)

    def drain(self) -> dict[str, list[bytes]]:
        """Per key, the payloads that arrived since the last drain, oldest first (at most the
        key's capacity from the network, which already dropped the oldest beyond that)."""
        out: dict[str, list[bytes]] = {}
        for key, cap in self.capacities.items():
            got: list[bytes] = []
            local = self._local[key]
            while local:
                self._take(got, local.popleft())
            sub = self._subs.get(key)
            if sub is not None:
                n = 0
                while n < cap and (sample := sub.try_recv()) is not None:
                    n += 1
                    payload = sample.payload
                    if len(payload) > MAX_COMMAND_BYTES:  # never copied out of Zenoh
                        self.oversize += 1
                    else:
                        got.append(payload.to_bytes())
                if n == cap:
                    self.overflows += 1
            out[key] = got
        return out

    def _take(self, got: list[bytes], payload: bytes) -> None:
        if len(payload) > MAX_COMMAND_BYTES:
            self.oversize += 1
        else:
            got.append(payload)

    def close(self) -> None:
        for sub in self._subs.values():
            sub.undeclare()
        self._subs.clear()


class RejectionLimiter:
    """At most one rejection per (key, code) per ``period_s``; counts the rest."""

    def __init__(self, period_s: float = REJECTION_PERIOD_S) -> None:
        self.period_s = period_s
        self._last: dict[tuple[str, str], float] = {}
        self._pending: dict[tuple[str, str], int] = {}
        self.suppressed = 0
        """Rejections not reported since start."""

    def admit(self, key: str, code: str, now: float) -> int | None:
        """None: suppress this one (counted). Else send it, reporting this many suppressed
        since the previous one of the kind."""
        k = (key, code)
        last = self._last.get(k)
        if last is not None and now - last < self.period_s:
            self._pending[k] = self._pending.get(k, 0) + 1
            self.suppressed += 1
            return None
        self._last[k] = now
        return self._pending.pop(k, 0)
