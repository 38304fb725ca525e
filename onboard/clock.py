"""The onboard loop's clock (design.md, "Time").

``RealtimeClock`` paces ticks to the wall clock with absolute deadlines (no drift: a late tick
does not shift later ones). A tick up to 25 periods late runs at once
(no state message is lost to a short stall). ``LockstepClock`` advances
exactly one period per tick and never sleeps: runs are deterministic and faster than real time.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Literal

ClockMode = Literal["realtime", "lockstep"]


class Clock(ABC):
    def __init__(self, period: float) -> None:
        if not period > 0:
            raise ValueError(f"clock period must be > 0 s, got {period}")
        self.period = period
        self.tick = 0
        self.overruns = 0
        """Tick slots skipped because the loop fell too far behind."""
        self.late_ticks = 0
        """Ticks that started more than one period after their deadline."""

    @abstractmethod
    def now(self) -> float:
        """Seconds since the clock started."""

    @abstractmethod
    def wait_next_tick(self) -> float:
        """Block until the next tick is due; returns its time."""

    def align(self) -> None:
        """Make the current time slot the loop's start, so the time spent starting up (backend
        connect, camera process, MPC build) is not counted as late or skipped ticks. Lockstep
        time only moves with ticks, so there is nothing to align."""
        return None


class LockstepClock(Clock):
    def now(self) -> float:
        return self.tick * self.period

    def wait_next_tick(self) -> float:
        self.tick += 1
        return self.now()


class RealtimeClock(Clock):
    max_catch_up = 25
    """A tick at most this many periods late runs at once (keeps the 100 Hz count through a
    short stall); later than that, the missed slots are skipped and counted as overruns."""
    spin_s = 0.0002
    """The end of each wait spins instead of sleeping. Kept short: under SCHED_FIFO every
    spun microsecond counts against the kernel's real-time budget (95 % of each second, then
    the thread is stopped for the rest), which a 1 ms spin with a ~8 ms tick used up."""

    def __init__(
        self,
        period: float,
        *,
        time_fn: Callable[[], float] = time.perf_counter,
        sleep_fn: Callable[[float], None] = time.sleep,
    ) -> None:
        super().__init__(period)
        self._time = time_fn
        self._sleep = sleep_fn
        self._t0 = time_fn()

    def now(self) -> float:
        return self._time() - self._t0

    def align(self) -> None:
        self.tick = int(self.now() / self.period)

    def wait_next_tick(self) -> float:
        self.tick += 1
        deadline = self.tick * self.period
        now = self.now()
        if now > deadline + self.period:
            self.late_ticks += 1
        if now > deadline + self.max_catch_up * self.period:
            # Far too late: skip to the current slot rather than bursting through stale ones.
            missed = int((now - deadline) // self.period)
            self.overruns += missed
            self.tick += missed
            deadline = self.tick * self.period
        remaining = deadline - self.now()
        if remaining > self.spin_s:
            self._sleep(remaining - self.spin_s)
        while self.now() < deadline:  # sleep() overshoots by up to ~0.1 ms: spin the rest
            pass
        return self.now()


def make_clock(mode: ClockMode, period: float) -> Clock:
    if mode == "realtime":
        return RealtimeClock(period)
    if mode == "lockstep":
        return LockstepClock(period)
    raise ValueError(f"clock mode {mode!r} must be 'realtime' or 'lockstep'")
