"""Scripted demonstrations recorded into a dataset, and their open-loop replay."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from flyinghand.groundstation.dataset.check import check_dataset, dataset_info
from flyinghand.groundstation.dataset.layout import EPISODES_PATH, DatasetError, data_path
from flyinghand.groundstation.demos import generate_demos
from flyinghand.groundstation.replay import load_episode, replay


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos") / "peg"
    summary = generate_demos("peg_in_hole", 1, out, seed=1, progress=False)
    return out, summary


def test_a_demo_is_kept_whole_with_its_scene(demo):
    out, summary = demo
    assert summary.kept == summary.successes == 1
    assert check_dataset(out) == []
    info = dataset_info(out)
    assert info["episodes"] == 1 and info["frames"] == summary.frames
    # ~50 Hz of an episode that runs until 2 s after success.
    r = summary.results[0]
    assert r.success_time_s is not None
    assert summary.frames == pytest.approx(r.duration_s * 50, abs=2)
    row = pq.read_table(out / EPISODES_PATH).to_pylist()[0]
    assert row["success"] is True
    events = json.loads(row["events"])
    scene = json.loads(next(e for e in events if e["kind"] == "scene")["detail"])
    assert scene["task"] == "peg_in_hole" and scene["seed"] == 1
    assert any(e["kind"] == "end" and e["detail"] == "success" for e in events)
    # The MPC's "max_iter" (its fixed real-time iteration count) is an accepted solve: mpc.ok
    # was 0.0 in every recorded frame while the MPC flew fine.
    table = pq.read_table(data_path(out, 0))
    ok = table.column("mpc.ok").to_numpy()
    solve_ms = table.column("mpc.solve_ms").to_numpy()
    assert ok.mean() == 1.0 and (solve_ms > 0).all()


def test_the_action_is_the_command_not_the_measured_pose(demo):
    out, _ = demo
    t = pq.read_table(data_path(out, 0))
    action = np.array(t.column("action").to_pylist())
    state = np.array(t.column("observation.state").to_pylist())
    assert action.shape == state.shape == (len(t), 8)
    lead = np.linalg.norm(action[:, :3] - state[:, :3], axis=1)
    assert lead.max() > 0.005  # the target leads the vehicle while it moves
    assert np.all(action[:, 7] == 1.0)  # the peg is held throughout
    assert 0.5 < state[-1, 7] < 0.9  # jaws closed on a 20 mm peg, not shut


def test_replay_with_the_recorded_seed_flies_the_recorded_path(demo):
    """Same scene, same disturbance draw: only the 50 Hz record of a 100 Hz command stream
    differs (each recorded action is held for two ticks)."""
    out, summary = demo
    figures = replay(out, 0)
    assert figures["rows_replayed"] >= summary.frames - 2
    assert figures["ee_deviation_mm_max"] < 5.0
    assert figures["success"] == 1
    other = replay(out, 0, disturbance_seed=11)  # other wind and model mismatch: drifts more
    assert figures["ee_deviation_mm_p95"] < other["ee_deviation_mm_p95"] < 40.0


def test_replay_names_a_missing_episode_and_a_missing_dataset(demo, tmp_path):
    out, _ = demo
    with pytest.raises(DatasetError, match="episode 4 is not in .* episodes 0..0"):
        load_episode(out, 4)
    with pytest.raises(DatasetError, match="not a dataset"):
        load_episode(tmp_path, 0)


def test_playback_moves_a_ghost_along_the_recorded_path(demo):
    import viser
    from flyinghand.webui.playback import EpisodePlayback

    out, _ = demo
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        pb = EpisodePlayback(server, out, fps=500)  # 10x speed: the test stays short
        assert pb.episode.options[0].startswith("0: insert the 20 mm peg")
        assert "success" in pb.episode.options[0]
        pb.play(0)
        pb.wait(10.0)
        state = pq.read_table(data_path(out, 0)).column("observation.state").to_pylist()
        np.testing.assert_allclose(pb.ghost_pos, state[-1][:3], atol=1e-9)
        assert "played" in pb.line.content
        with pytest.raises(DatasetError, match="episode 3 has no data file"):
            pb.play(3)
    finally:
        server.stop()


def test_recorded_solver_status_matches_the_controllers_own_count(tmp_path, monkeypatch):
    """Every 7th QP made to fail (HPIPM min_step): the controller flies its previous plan
    there, and the recorded ``mpc.ok`` / ``mpc.status`` say so row by row."""
    import dataclasses
    import itertools

    from flyinghand.onboard.mpc import controller as mpc_controller
    from flyinghand.onboard.mpc import solver as mpc_solver
    from flyinghand.shared.messages import SOLVER_STATUSES

    controllers = []
    init = mpc_controller.MPCController.__init__

    def capture(self, *args, **kwargs):
        init(self, *args, **kwargs)
        controllers.append(self)

    step, calls = mpc_solver.RTISolver.step, itertools.count(1)

    def failing_every_7th(self, x0):
        result = step(self, x0)
        return dataclasses.replace(result, status=2) if next(calls) % 7 == 0 else result

    monkeypatch.setattr(mpc_controller.MPCController, "__init__", capture)
    monkeypatch.setattr(mpc_solver.RTISolver, "step", failing_every_7th)
    out = tmp_path / "peg"
    generate_demos("peg_in_hole", 1, out, seed=1, keep_failures=True, progress=False)
    (mpc,) = controllers
    accepted = 1 - mpc.solves_refused / mpc.solves
    assert mpc.solves_refused > 0.1 * mpc.solves

    table = pq.read_table(data_path(out, 0))
    ok = table.column("mpc.ok").to_numpy()
    status = table.column("mpc.status").to_numpy()
    names = [SOLVER_STATUSES[int(k)] for k in status]
    # Rows are every other tick of the controller's: its fraction within two rows' share.
    assert abs(ok.mean() - accepted) < 2 / len(ok)
    assert set(names) == {"max_iter", "fallback:min_step"}
    assert [n == "fallback:min_step" for n in names] == [v == 0 for v in ok]
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["features"]["mpc.status"]["categories"] == list(SOLVER_STATUSES)
