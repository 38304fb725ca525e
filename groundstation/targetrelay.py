"""The ground's EE-target publisher, in a process of its own.

Onboard holds the vehicle when no target has arrived for 0.3 s. In the station's process every
Python thread shares one interpreter lock with the UI, the link's callbacks and the autopilot:
on a 2-core machine shared with a software-rendering browser and the twin, the target sender
waited up to 230 ms for it even at SCHED_FIFO (the lock's holder, at normal priority, was
preempted), and tracking dropped to HOLD every few seconds. Here the publisher has an
interpreter of its own, and its Zenoh threads run at its real-time priority too (they are
started after it takes it, and inherit it).

The station hands over each target as encoded bytes and the relay puts it at once. If the
station falls silent for longer than 1.5 send periods, the relay puts the newest target again,
once a period — the same message, so onboard sees no motion and no new sequence number — but for
at most ``keepalive_s``: a station that has hung (or died) for longer stops the stream, and
onboard's failsafe takes over as it must. ``stop()`` ends the stream at once (the station sends
nothing in DISARMED, LAND or ESTOP). Every put's time is kept in shared memory (the newest 1024;
a ``stop`` is kept as NaN) for the station to show how regular the stream onboard receives is.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from multiprocessing.sharedctypes import Synchronized

import numpy as np
import zenoh
from flyinghand.shared.channel import Channel
from flyinghand.shared.realtime import take_realtime_priority
from flyinghand.shared.transport import TransportConfig, open_session

RELAY_RT_PRIORITY = 10
"""SCHED_FIFO priority (where permitted): above a browser and the renderers, below an onboard
loop sharing the machine (20) and its publishers (19)."""
KEEPALIVE_S = 2.0
"""Longest a silent station's last target is repeated (onboard's failsafe holds after 0.3 s
without one; this bounds how long a hung station can keep a target alive; a station that
exits stops the stream at once). At 1 s, a second browser opening the page on a 2-core
machine stalled the station long enough for onboard to HOLD (the relay went quiet, then no
command of any kind for 0.31 s)."""
REPEAT_AFTER = 1.2
"""Send periods of silence from the station before its last target is put again (its sends
jitter by a few ms; a repeat is only for a stall)."""
RING = 1024
START_TIMEOUT_S = 30.0


class TargetRelayError(RuntimeError):
    """The relay process is not running (did not start, or died); the message says why."""


def _relay(
    chan: Channel,
    transport: TransportConfig,
    key: str,
    period_s: float,
    keepalive_s: float,
    priority: int,
    times,
    count: Synchronized,
    repeats: Synchronized,
) -> None:
    # Before the session: Zenoh's threads, started by it, inherit the priority.
    take_realtime_priority(priority, "ground target relay")
    session = open_session(transport)
    pub = session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )

    def mark(t: float) -> None:
        n = count.value
        times[n % RING] = t
        count.value = n + 1

    def put(payload: bytes) -> None:
        pub.put(payload)
        mark(time.monotonic())

    chan.send("ready")
    last: bytes | None = None
    fresh_at = due = float("inf")
    try:
        while True:
            wait = None if last is None else max(0.0, due - time.monotonic())
            if chan.poll(wait):
                m = chan.recv()
                if m == "close":
                    return
                if m == "stop":
                    if last is not None:
                        mark(float("nan"))  # a pause of the stream, not a late put
                    last = None
                    continue
                assert isinstance(m, bytes)
                put(m)
                last, fresh_at = m, time.monotonic()
                due = fresh_at + REPEAT_AFTER * period_s
                continue
            now = time.monotonic()
            if last is None or now - fresh_at > keepalive_s:
                last = None  # the station went quiet: so does the stream (a gap, measured)
                continue
            put(last)
            repeats.value += 1
            due = max(due + period_s, now)
    except EOFError:
        return  # the station's process is gone: stop streaming
    finally:
        session.close()


class TargetRelay:
    def __init__(
        self,
        transport: TransportConfig,
        key: str,
        period_s: float,
        *,
        keepalive_s: float = KEEPALIVE_S,
        priority: int = RELAY_RT_PRIORITY,
    ) -> None:
        ctx = mp.get_context("spawn")  # never fork a process that holds Zenoh sessions
        self._times = ctx.RawArray("d", RING)
        self._count = ctx.Value("q", 0, lock=False)
        self._repeats = ctx.Value("q", 0, lock=False)
        self._chan, child = Channel.pair()
        args = (child, transport, key, period_s, keepalive_s, priority)
        self._proc = ctx.Process(
            target=_relay,
            args=(*args, self._times, self._count, self._repeats),
            name="ground-target-relay",
            daemon=True,
        )
        self._proc.start()
        child.close()
        if not self._chan.poll(START_TIMEOUT_S) or self._recv_ready() != "ready":
            self.close()
            raise TargetRelayError(
                f"the target relay process did not start within {START_TIMEOUT_S:.0f} s "
                f"(exit code {self._proc.exitcode})"
            )

    def _recv_ready(self) -> object:
        try:
            return self._chan.recv()
        except EOFError:
            return None

    def send(self, payload: bytes) -> None:
        """Put this encoded target now (and keep it alive while the station is briefly late)."""
        try:
            self._chan.send(payload)
        except OSError as exc:
            raise TargetRelayError(
                f"the target relay process is gone (exit code {self._proc.exitcode}): {exc}"
            ) from exc

    def stop(self) -> None:
        """Stream nothing until the next ``send``."""
        with contextlib.suppress(OSError):
            self._chan.send("stop")

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def repeats(self) -> int:
        """Puts of a target again because the station was late (since start)."""
        return int(self._repeats.value)

    def put_times(self) -> np.ndarray:
        """The newest puts' times (monotonic s, oldest first; at most 1024; NaN where the
        station stopped the stream)."""
        n = int(self._count.value)
        ring = np.frombuffer(self._times, float).copy()
        if n <= RING:
            return ring[:n]
        i = n % RING
        return np.concatenate([ring[i:], ring[:i]])

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._chan.send("close")
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=2.0)
        self._chan.close()
