"""Each task's scripted pilot through the full closed loop (MPC + L1, onboard checks, twin with
its default disturbances) succeeds on at least 95 % of 20 seeds."""

from __future__ import annotations

import pytest
from flyinghand.groundstation.demos import scripted_results
from flyinghand.onboard.twin.tasks import TASKS


@pytest.mark.parametrize("name", list(TASKS))
def test_scripted_pilot_succeeds_on_95_percent_of_20_seeds(name):
    results = scripted_results(name, range(20))
    failed = [(r.seed, r.end_reason) for r in results if not r.success]
    assert len(failed) <= 1, f"{name}: {len(failed)} of 20 seeds failed: {failed}"
    # About the paper's ~12 s per episode (they run until 2 s after success).
    durations = [r.duration_s for r in results if r.success]
    assert min(durations) > 5.0 and max(durations) < 20.0
