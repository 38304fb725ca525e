"""The onboard loop's clock (design.md, "Time").

``RealtimeClock`` paces ticks to the wall clock with absolute deadlines (no drift; a late tick
does not shift later ones, missed deadlines are counted and skipped). ``LockstepClock`` advances
exactly one period per tick and never sleeps: runs are deterministic and faster than real time.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from typing import Literal

ClockMode = Literal["realtime", "lockstep"]


class Clock(ABC):
    def __init__(self, period: float) -> None:
        if not period > 0:
            raise ValueError(f"clock period must be > 0 s, got {period}")
        self.period = period
        self.tick = 0
        self.overruns = 0

    @abstractmethod
    def now(self) -> float:
        """Seconds since the clock started."""

    @abstractmethod
    def wait_next_tick(self) -> float:
        """Block until the next tick is due; returns its time."""


class LockstepClock(Clock):
    def now(self) -> float:
        return self.tick * self.period

    def wait_next_tick(self) -> float:
        self.tick += 1
        return self.now()


class RealtimeClock(Clock):
    def __init__(self, period: float) -> None:
        super().__init__(period)
        self._t0 = time.perf_counter()

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def wait_next_tick(self) -> float:
        self.tick += 1
        deadline = self.tick * self.period
        now = self.now()
        if now > deadline + self.period:
            # Too late for this slot: skip to the next one rather than bursting to catch up.
            missed = int((now - deadline) // self.period)
            self.overruns += missed
            self.tick += missed
            deadline = self.tick * self.period
        remaining = deadline - self.now()
        if remaining > 0.002:
            time.sleep(remaining - 0.001)
        while self.now() < deadline:  # the last millisecond spins: sleep() overshoots by ~0.1 ms
            pass
        return self.now()


def make_clock(mode: ClockMode, period: float) -> Clock:
    if mode == "realtime":
        return RealtimeClock(period)
    if mode == "lockstep":
        return LockstepClock(period)
    raise ValueError(f"clock mode {mode!r} must be 'realtime' or 'lockstep'")
