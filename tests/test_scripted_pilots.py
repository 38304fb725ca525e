"""Each task's scripted pilot through the full closed loop (the default stack: MPC + L1 with
the PID for take-off and hover, onboard checks, twin with its default disturbances) completes
its task on seed 0. Success rates over many seeds are a benchmark, not a test:
``flyinghand bench pilots --seeds 20`` (the README quotes its table)."""

from __future__ import annotations

import pytest
from flyinghand.groundstation.autopilot.evaluate import summary
from flyinghand.groundstation.demos import scripted_results
from flyinghand.groundstation.episode import TRACKING_METRIC
from flyinghand.onboard.twin.tasks import TASKS

DONE = {  # each task's task-space figure once it succeeded (its success detector's thresholds)
    "peg_in_hole": ("peg_tip_to_axis_m", lambda m: m < 0.025),
    "rotate_valve": ("valve_turned_deg", lambda deg: abs(deg) >= 330),
    "pick_and_place": ("object_to_spot_m", lambda m: m < 0.03),
    "open_and_retrieve": ("drawer_opened_m", lambda m: m >= 0.12),
}

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("name", list(TASKS))
def test_scripted_pilot_completes_its_task(name):
    (r,) = scripted_results(name, range(1))
    assert r.success, f"{name} seed 0: {r.end_reason}"
    assert r.end_reason == "success"
    # About the paper's ~12 s per episode (they run until 2 s after success).
    assert 5.0 < r.duration_s < 20.0
    key, done = DONE[name]
    assert done(r.metrics[key]), r.metrics
    assert r.metrics[TRACKING_METRIC] < 0.05
    figures = summary([r], wall_s=1.0)
    assert figures[f"{key}_median"] == r.metrics[key]
    assert list(figures).index(f"{key}_median") < list(figures).index(f"{TRACKING_METRIC}_median")
