import pytest
from flyinghand.onboard.clock import LockstepClock, RealtimeClock, make_clock


class FakeTime:
    def __init__(self) -> None:
        self.t = 100.0

    def time(self) -> float:
        self.t += 1e-5  # every reading costs a little time, so spin-waits terminate
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


def test_lockstep_advances_one_period_per_tick():
    c = LockstepClock(0.01)
    assert [c.wait_next_tick() for _ in range(3)] == pytest.approx([0.01, 0.02, 0.03])


def test_realtime_keeps_absolute_deadlines_without_drift():
    ft = FakeTime()
    c = RealtimeClock(0.01, time_fn=ft.time, sleep_fn=ft.sleep)
    stamps = [c.wait_next_tick() for _ in range(100)]
    assert stamps[-1] == pytest.approx(1.0, abs=1e-3)
    assert c.overruns == 0 and c.late_ticks == 0


def test_realtime_catches_up_short_stalls_and_skips_long_ones():
    ft = FakeTime()
    c = RealtimeClock(0.01, time_fn=ft.time, sleep_fn=ft.sleep)
    c.wait_next_tick()
    ft.t += 0.03  # a 30 ms stall: the next ticks run at once, none is lost
    c.wait_next_tick()
    assert c.late_ticks == 1 and c.overruns == 0
    ft.t += 0.5  # a 500 ms stall: the stale slots are skipped and counted
    c.wait_next_tick()
    assert c.overruns >= 45
    assert c.now() == pytest.approx(c.tick * c.period, abs=1e-3)


def test_bad_mode_and_period_are_named():
    with pytest.raises(ValueError, match="'warp'"):
        make_clock("warp", 0.01)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="period must be > 0"):
        LockstepClock(0.0)


def test_align_forgives_the_start_up_time():
    """A slow start (camera process, MPC build) is not reported as late or skipped ticks."""
    ft = FakeTime()
    c = RealtimeClock(0.01, time_fn=ft.time, sleep_fn=ft.sleep)
    ft.t += 0.5  # start-up took 50 periods
    c.align()
    start = c.now()
    c.wait_next_tick()
    assert c.late_ticks == 0 and c.overruns == 0
    assert 0.0 < c.now() - start <= 0.0101  # the next slot, not a burst of stale ones
