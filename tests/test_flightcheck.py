"""The flight check's diagnosis of a low state rate: a slow loop or states lost on the way."""

import pytest
from conftest import make_telemetry
from flyinghand.groundstation.flightcheck import _rate_problem, _where_states_went
from flyinghand.shared import messages as msg


def telemetry(late: int, overruns: int, superseded: int) -> msg.Telemetry:
    return make_telemetry(overruns=overruns, late_ticks=late, messages_superseded=superseded)


def test_a_slow_loop_is_told_apart_from_states_lost_on_the_link(vehicle_state):
    s0 = vehicle_state(seq=1000, stamp=20.0)
    # The loop ticked 860 times in 10 s (onboard clock) and every state arrived.
    slow = _where_states_went(
        s0,
        vehicle_state(seq=1860, stamp=30.0),
        telemetry(5, 0, 2),
        telemetry(282, 40, 2),
        received=860,
    )
    assert slow["onboard_tick_hz"] == pytest.approx(86.0)
    assert slow["state_delivered_pct"] == pytest.approx(100.0)
    assert (slow["late_ticks"], slow["overruns"], slow["states_superseded"]) == (277, 40, 0)
    figures = {"state_rate_hz": 86.0, **slow}
    assert _rate_problem(figures, 90) == (
        "state at 86 Hz < 90: onboard ticked at 86 Hz (277 ticks late, 40 skipped),"
        " 100 % of its states arrived (0 outbox messages superseded)"
    )
    # The loop kept 100 Hz but a fifth of its states never reached this station.
    lossy = _where_states_went(s0, vehicle_state(seq=2000, stamp=30.0), None, None, received=800)
    assert lossy["onboard_tick_hz"] == pytest.approx(100.0)
    assert lossy["state_delivered_pct"] == pytest.approx(80.0)
    assert "late_ticks" not in lossy  # no telemetry seen: nothing claimed about the loop
    assert "80 % of its states arrived" in _rate_problem({"state_rate_hz": 80.0, **lossy}, 90)


def test_no_state_advance_reads_as_zero_not_a_division_error(vehicle_state):
    s = vehicle_state(seq=5, stamp=1.0)
    out = _where_states_went(s, s, None, None, received=0)
    assert out == {"onboard_tick_hz": 0.0, "state_delivered_pct": 0.0}
