"""Each task's scripted pilot through the full closed loop (MPC + L1, onboard checks, twin with
its default disturbances) succeeds on at least 95 % of 20 seeds."""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor

import pytest
from flyinghand.onboard.twin.tasks import TASKS

SEEDS = range(int(os.environ.get("FLYINGHAND_PILOT_SEEDS", "20")))


def _episode(job: tuple[str, int]) -> tuple[int, bool, str]:
    from flyinghand.groundstation.episode import run_episode
    from flyinghand.groundstation.pilots import scripted_pilot
    from flyinghand.onboard.bench.flight import make_controller
    from flyinghand.onboard.twin.tasks import make_task
    from flyinghand.shared.vehicle import load_vehicle_params

    name, seed = job
    params = load_vehicle_params()
    task = make_task(name, seed)
    r = run_episode(
        params, task, scripted_pilot(task, seed), make_controller("full", params), seed=seed
    )
    return seed, r.success, r.end_reason


@pytest.mark.parametrize("name", list(TASKS))
def test_scripted_pilot_succeeds_on_95_percent_of_20_seeds(name):
    workers = min(len(os.sched_getaffinity(0)), 4)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        results = list(pool.map(_episode, [(name, s) for s in SEEDS]))
    failed = [(seed, why) for seed, ok, why in results if not ok]
    assert len(failed) <= 1, f"{name}: {len(failed)} of {len(SEEDS)} seeds failed: {failed}"
