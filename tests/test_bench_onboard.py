"""``bench onboard``: the flight stack's CPU by component, the twin's work left out."""

import json
import subprocess
import sys

import pytest
from flyinghand.onboard.bench.onboard import LOOP_PARTS


@pytest.mark.timeout(300)
def test_the_budget_counts_every_part_once_and_leaves_the_world_out(tmp_path):
    out = tmp_path / "onboard.json"
    cmd = [sys.executable, "-m", "flyinghand.groundstation.cli", "bench", "onboard"]
    # Its own process: the bench pins itself to one core and takes SCHED_FIFO.
    run = subprocess.run(
        [*cmd, "--seconds", "4", "--json", str(out)], capture_output=True, text=True, timeout=280
    )
    assert run.returncode == 0, run.stderr[-3000:]
    f = json.loads(out.read_text())
    assert f["ticks"] == 400
    parts = [*LOOP_PARTS, "loop_other", "zenoh_runtime"]
    for p in parts:
        assert f[f"{p}_cpu_ms_per_s"] > 0, p  # every part of the stack ran and was counted
    total = sum(f[f"{p}_cpu_ms_per_s"] for p in parts)
    assert f["flight_stack_cpu_ms_per_s"] == pytest.approx(total)
    assert f["headroom_pct_of_one_core"] == pytest.approx(100 * (1 - total / 1000))
    # The MPC is most of it; the twin's physics ran in the loop but is not in the budget.
    assert f["mpc_cpu_ms_per_s"] > 0.4 * total
    assert f["world_excluded_ms_per_tick_p50"] > 0.1
    assert f["loop_thread_stack_ms_p50"] < f["mpc_ms_per_tick_p50"] + 3.0
    # Cameras and the link really ran: frames and states reached the other process.
    assert f["camera_frames_per_s"] > 10
    assert f["subscriber_samples"] > 400
    # The outbox's and the camera driver's threads are counted by their Python names.
    assert "outbox" not in f["zenoh_runtime_threads"]
    assert "twin-camera" not in f["zenoh_runtime_threads"]
