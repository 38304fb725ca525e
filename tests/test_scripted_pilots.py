"""Each task's scripted pilot through the full closed loop (the default stack: MPC + L1 with
the PID for take-off and hover, onboard checks, twin with its default disturbances) completes
its task on seed 0. Success rates over many seeds are a benchmark, not a test:
``flyinghand bench pilots --seeds 20`` (the README quotes its table)."""

from __future__ import annotations

import pytest
from flyinghand.groundstation.demos import scripted_results
from flyinghand.onboard.twin.tasks import TASKS

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("name", list(TASKS))
def test_scripted_pilot_completes_its_task(name):
    (r,) = scripted_results(name, range(1))
    assert r.success, f"{name} seed 0: {r.end_reason}"
    assert r.end_reason == "success"
    # About the paper's ~12 s per episode (they run until 2 s after success).
    assert 5.0 < r.duration_s < 20.0
