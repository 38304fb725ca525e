"""The flight loop never waits on the network: link faults a field team would try, against the
onboard service as its own process (realtime clock, 127.0.0.1, the default stack), with the
misbehaving peers as separate processes and a healthy client holding a fixed EE target
(``flyinghand.onboard.bench.link``; ``flyinghand bench link`` prints the same figures).

Bounds (issue 11): the EE within 3 cm of the held target, the process alive, and the loop's
period p99 <= 12 ms, max <= 30 ms, no overrun, state >= 95 Hz — whenever the same process met
those with no faulty peer in a quiet window just before. A 2-core VM in its slow hours misses
them with no fault at all (the loop needs ~8.5 ms of each 10 ms tick there, and a quiet loop's
p99 alone reached 16-26 ms); then the fault window is held against the quiet one instead, wide
enough for the VM's own noise, far below what waiting on the network costs (see the bounds
below). Each run prints which bounds it used. On the code before issue 11 (77a3e4a^, run with
this file's client and peers) the faults cost the loop seconds: slow subscriber max 5034 ms,
539 overruns, EE 695 cm; flood: p99 192 ms, state 32 Hz, EE 224 cm, onboard dead.
"""

from __future__ import annotations

import math

import pytest
from flyinghand.onboard.bench.link import _wait, held_flight, run_flood, run_slow_subscriber
from flyinghand.onboard.inbox import REJECTION_PERIOD_S
from flyinghand.shared import messages as msg
from flyinghand.shared.messages import Mode, StatusCode

PERIOD_P99_MS = 12.0
PERIOD_MAX_MS = 30.0
EE_BOUND_CM = 3.0
STATE_RATE_HZ = 95.0
# The bounds against the quiet window sit between two regimes measured here: a fault that
# blocks or starves the loop (before issue 11: max 5186 ms and EE 292 cm under the slow
# subscriber; 278 overruns in 3 s, state 19 Hz and EE 102 cm under the flood) and the noise of
# a 2-core VM sharing itself with a faulty peer at 100 % CPU (1 GB of garbage through the
# kernel in 3 s): over ten runs the flood's p99 came out 0.9-2.1x the quiet one's, its state
# rate 0.83-1.0x.
P99_SLACK = 3.0
"""The fault window's p99 may be this many times the quiet one's."""
MAX_SLACK_MS = 100.0
"""The fault window's worst period may exceed the quiet window's worst by this much."""
OVERRUN_SLACK_PER_S = 5.0
"""The fault window's overruns per second may exceed twice the quiet ones by this much."""
STATE_SHARE = 0.6
"""State at the healthy client: at least this share of the quiet window's rate."""


@pytest.fixture
def flight(tmp_path):
    log_path = tmp_path / "onboard.log"
    try:
        with held_flight(log_path) as f:
            yield f
    finally:
        if log_path.exists():
            print(log_path.read_text(errors="replace")[-3000:])


def _summary(fig: dict) -> str:
    return ", ".join(f"{k} {v:.2f}" if isinstance(v, float) else f"{k} {v}" for k, v in fig.items())


def _machine_holds_the_bounds(quiet: dict) -> bool:
    """Whether the loop met issue 11's absolute bounds with no faulty peer at all."""
    return (
        quiet["loop_period_ms_p99"] <= PERIOD_P99_MS
        and quiet["loop_period_ms_max"] <= PERIOD_MAX_MS
        and quiet["loop_overruns"] == 0
        and quiet["state_rate_hz"] >= STATE_RATE_HZ
    )


def _assert_loop_held(fig: dict, quiet: dict, *, modes: set[str]) -> None:
    summary = f"fault: {_summary(fig)}\nquiet: {_summary(quiet)}"
    print(summary)
    assert fig["onboard_alive"] == 1, "the onboard process died"
    assert fig["ee_deviation_cm_max"] <= EE_BOUND_CM, summary
    assert set(fig["modes"].split(",")) <= modes, summary
    if _machine_holds_the_bounds(quiet):
        # The machine can hold the figures: the fault must not cost any of them.
        print("bounds: issue 11's absolute ones (the quiet window met them)")
        assert fig["loop_period_ms_p99"] <= PERIOD_P99_MS, summary
        assert fig["loop_period_ms_max"] <= PERIOD_MAX_MS, summary
        assert fig["loop_overruns"] == 0, summary
        assert fig["state_rate_hz"] >= STATE_RATE_HZ, summary
        return
    # A VM in its slow hours misses them with no fault at all: hold the fault window against
    # the quiet one instead.
    print("bounds: against the quiet window (it missed the absolute ones)")
    p99_bound = max(PERIOD_P99_MS, P99_SLACK * quiet["loop_period_ms_p99"])
    assert fig["loop_period_ms_p99"] <= p99_bound, summary
    max_bound = max(PERIOD_MAX_MS, quiet["loop_period_ms_max"] + MAX_SLACK_MS)
    assert fig["loop_period_ms_max"] <= max_bound, summary
    quiet_rate = quiet["loop_overruns"] / quiet["window_s"]
    assert fig["loop_overruns"] / fig["window_s"] <= 2 * quiet_rate + OVERRUN_SLACK_PER_S, summary
    state_floor = min(STATE_RATE_HZ, STATE_SHARE * quiet["state_rate_hz"])
    assert fig["state_rate_hz"] >= state_floor, summary


def test_a_slow_subscriber_does_not_stall_the_loop(flight, tmp_path):
    r = run_slow_subscriber(flight, tmp_path)
    fig = r.figures
    assert fig["bad_targets_sent"] >= 3000  # ~100 per second for 32 s
    assert fig["slow_subscriber_samples"] <= 5 * 33  # it really was slow
    _assert_loop_held(fig, r.quiet, modes={"TRACKING"})
    assert not flight.observer.non_finite, flight.observer.non_finite[:3]


def test_a_flood_of_bad_payloads_does_not_starve_the_loop(flight, tmp_path):
    r = run_flood(flight, tmp_path)
    fig = r.figures
    assert fig["flood_payloads_sent"] >= 100_000, fig
    # The flood drowns the healthy client's targets on the same key (a ring keeps the newest
    # payloads, a tick checks the newest few): onboard may HOLD at the last safe pose, and
    # tracks again once the flood is over.
    _assert_loop_held(fig, r.quiet, modes={"TRACKING", "HOLD"})
    _wait(lambda: flight.link.state.latest.mode is Mode.TRACKING, 5, "TRACKING after the flood")
    assert not flight.observer.non_finite, flight.observer.non_finite[:3]

    # Rejections: at most one per (key, code) per period, never echoing a payload.
    w = r.window
    rejected = [s for s in w.statuses if not s.accepted]
    pairs = {(s.ref_key, s.code) for s in rejected}
    bound = len(pairs) * (math.ceil((w.t1 - w.t0) / REJECTION_PERIOD_S) + 1)
    print(f"{len(rejected)} rejection statuses over {len(pairs)} (key, code) pairs, bound {bound}")
    assert len(rejected) <= bound
    assert fig["reason_chars_max"] <= msg.MAX_REASON_CHARS
    keys = {flight.link.keys.ee_target, flight.link.keys.mode_cmd}
    for key in keys:  # each key's garbage named for what it is
        codes = {s.code for s in rejected if s.ref_key == key}
        assert {StatusCode.MALFORMED, StatusCode.SCHEMA_MISMATCH} <= codes, (key, codes)
    assert fig["suppressed_rejections_reported"] > 1000  # counted, not echoed
    assert r.log_growth_bytes <= 64_000

    # The link's health, as onboard counts it, reaches the ground.
    assert fig["inbox_overflows"] > 100  # rings found full on many of the flood's ~300 ticks
    assert fig["commands_shed"] > 1000  # superseded targets, never decoded
    assert fig["oversize_payloads"] > 0  # the 100 kB ones
    assert fig["rejections_suppressed"] >= fig["suppressed_rejections_reported"]
