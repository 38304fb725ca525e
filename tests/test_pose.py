"""One EE pose type, one bounded-step rule (station limiter = onboard shaper), one chunk schedule
(the in-process ACT pilot and the live autopilot)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from flyinghand.groundstation.autopilot.features import POSE_DIM, from_policy, to_policy
from flyinghand.groundstation.autopilot.handover import HandoverConfig, RateLimiter
from flyinghand.groundstation.autopilot.pilot import ACTPilot
from flyinghand.groundstation.autopilot.schedule import ACTION_HZ, Chunk, ChunkSchedule
from flyinghand.groundstation.autopilot.spaces import EE
from flyinghand.onboard.controller import Reference
from flyinghand.onboard.reference import Goal, ReferenceShaper
from flyinghand.shared.pilot import Observation
from flyinghand.shared.pose import EEPose, step_toward
from flyinghand.shared.rotations import log_so3, rot_z

DT = 0.01


def test_a_pose_round_trips_through_its_row_and_says_when_it_is_not_finite():
    p = EEPose.of((0.4, -0.1, 1.2), (0.0, 0.0, 0.0, -1.0), 0.3)  # w < 0: the same rotation
    row = p.row()
    assert row.shape == (8,) and row[3] >= 0 and np.allclose(row[3:7], [0, 0, 0, 1])
    q = EEPose.from_row(row)
    assert np.allclose(q.R, p.R) and np.array_equal(q.pos, p.pos) and q.gripper == 0.3
    assert p.finite() and not EEPose(np.array([0, np.nan, 1.0]), np.eye(3)).finite()


def test_step_toward_takes_a_goal_in_reach_exactly_and_cuts_a_far_one_at_the_limits():
    R0, goal_R = np.eye(3), rot_z(0.5)
    pos, R, slowed = step_toward(np.zeros(3), R0, np.array([0.003, 0.0, 0.0]), goal_R, 0.01, 1.0)
    assert not slowed and np.array_equal(pos, [0.003, 0, 0]) and np.array_equal(R, goal_R)
    pos, R, slowed = step_toward(np.zeros(3), R0, np.array([3.0, 4.0, 0.0]), goal_R, 0.01, 0.02)
    assert slowed and np.allclose(pos, [0.006, 0.008, 0.0])
    assert np.linalg.norm(log_so3(R)) == pytest.approx(0.02)


def test_the_station_limiter_and_the_onboard_shaper_move_a_pose_alike():
    """A target the station has shaped is not slowed again onboard: same rule, same limits."""
    start = EEPose.of((0.5, 0.0, 1.2))
    goal = EEPose(np.array([0.9, 0.3, 1.0]), rot_z(1.2), 1.0)
    cfg = HandoverConfig(max_speed=0.4, max_ang_speed=0.8, max_dt_s=DT)
    limiter = RateLimiter(start, cfg)
    shaper = ReferenceShaper(max_speed=0.4, max_ang_speed=0.8)
    shaper.reset(Reference(start.pos, start.R, np.zeros(4)))
    for _ in range(250):  # 2.5 s: far enough to arrive
        out = limiter.step(goal, DT)
        ref = shaper.step(Goal(goal, np.zeros(4)), DT)
        assert np.allclose(out.pos, ref.ee_pos, atol=1e-12)
        assert np.allclose(out.R, ref.ee_R, atol=1e-12)
    assert np.array_equal(out.pos, goal.pos) and out.gripper == 1.0


def test_the_schedule_flies_a_chunks_rows_at_50hz_then_holds_its_last_flown_row():
    rows = np.arange(10, dtype=float)[:, None] * np.ones((10, 8))
    s = ChunkSchedule(execute=4)
    assert s.due(0.0) and s.action(0.0) is None
    s.fly(Chunk(rows, t_obs=1.0))
    got = [s.action(1.0 + i * DT)[0] for i in range(10)]
    assert got == [0, 0, 1, 1, 2, 2, 3, 3, 3, 3]  # 100 Hz asks, 50 Hz rows, 4 flown
    assert not s.due(1.0 + 3 / ACTION_HZ) and s.due(1.0 + 4 / ACTION_HZ)
    assert s.due(1.0 + 3 / ACTION_HZ, lead_s=1 / ACTION_HZ)  # a lead asks a row early
    assert not s.is_newer(Chunk(rows, t_obs=0.5)) and s.is_newer(Chunk(rows, t_obs=1.2))


class RampPolicy:
    """A fake ACT policy: chunk row i is the observed position + i mm along x."""

    def __init__(self) -> None:
        self.camera_names = ["ee"]
        self.cfg = SimpleNamespace(chunk=5)  # what ACTPilot reads of ACTPolicy.cfg
        self.space = EE  # ...and the space its rows are in
        self.calls: list[np.ndarray] = []

    def predict_raw(self, jpegs: dict[str, bytes], state8: np.ndarray) -> np.ndarray:
        self.calls.append(state8)
        base = np.tile(to_policy(state8), (self.cfg.chunk, 1))
        base[:, 0] += 1e-3 * np.arange(self.cfg.chunk)
        assert base.shape == (self.cfg.chunk, POSE_DIM)
        return base


def fly(pilot: ACTPilot, ticks: int) -> list[float]:
    xs = []
    for i in range(ticks):
        obs = Observation(i * DT, EEPose.of((0.0, 0.0, 1.0)), images={"ee": b"jpeg"})
        xs.append(float(pilot.act(obs).pos[0]))
    return xs


def test_the_act_pilot_queries_when_the_flown_part_of_a_chunk_runs_out():
    policy = RampPolicy()
    xs = fly(ACTPilot(policy, execute=3), 12)  # 3 rows = 6 ticks per chunk
    assert len(policy.calls) == 2
    assert np.allclose(xs, 1e-3 * np.array([0, 0, 1, 1, 2, 2] * 2))
    policy = RampPolicy()
    fly(ACTPilot(policy), 20)  # the whole chunk: 5 rows = 10 ticks
    assert len(policy.calls) == 2


def test_temporal_ensembling_queries_every_row_and_averages_what_was_predicted_for_it():
    policy = RampPolicy()
    xs = fly(ACTPilot(policy, ensemble=0.0), 6)  # equal weights
    assert len(policy.calls) == 3  # at ticks 0, 2, 4
    # Row 1 (ticks 2-3): chunk 0 says 1 mm, chunk 1 says 0 mm -> 0.5 mm.
    assert xs[2] == pytest.approx(0.5e-3) and xs[4] == pytest.approx(1e-3)  # (2 + 1 + 0) / 3


def test_an_act_pilot_without_its_cameras_holds_the_measured_pose():
    policy = RampPolicy()
    pilot = ACTPilot(policy)
    obs = Observation(0.0, EEPose.of((0.1, 0.2, 1.0), gripper=0.4))
    out = pilot.act(obs)
    assert np.array_equal(out.pos, [0.1, 0.2, 1.0]) and out.gripper == 0.4 and not policy.calls
    assert from_policy(to_policy(obs.ee.row())).shape == (8,)
