"""The joint-space baseline (the paper's Table II): what it learns from the same demos, and how
its configurations fly as EE targets."""

import numpy as np
import pytest
from conftest import OVERFIT_SEEDS, OVERFIT_TASK, recorded_rows
from flyinghand.groundstation.autopilot.data import load_episodes
from flyinghand.groundstation.autopilot.errors import PolicyError
from flyinghand.groundstation.autopilot.features import to_policy
from flyinghand.groundstation.autopilot.spaces import (
    EE,
    JOINT,
    command_lag_rows,
    joint_actions,
    space,
)
from flyinghand.shared.pilot import Observation
from flyinghand.shared.pose import EEPose
from flyinghand.shared.rotations import quat_to_matrix
from flyinghand.shared.vehicle import default_params

HW = (60, 80)


def test_a_recorded_configuration_flies_back_to_the_recorded_ee_pose(demo_dataset):
    """The conversion flight uses (forward kinematics of base pose + joints) gives the EE pose
    the recorder stored for the same rows: the two spaces describe one flight."""
    values, _ = recorded_rows(demo_dataset)
    arm = default_params().arm
    for row in (0, 150, len(values["observation.state"]) - 1):
        base = np.array(values["observation.base_pose"][row])
        raw = np.concatenate([base, values["observation.joints"][row], [0.5]])
        target = JOINT.target(JOINT.to_policy(raw), arm)
        ee = EEPose.from_row(np.array(values["observation.state"][row]))
        assert np.linalg.norm(target.pos - ee.pos) < 1e-3, row  # float32 columns
        assert np.abs(target.R - ee.R).max() < 2e-3, row
        assert target.gripper == 0.5


def test_the_command_lag_is_found_where_the_response_trails():
    t = np.linspace(0, 4, 200)
    target = np.stack([np.sin(t), np.cos(2 * t), t / 4], axis=1)
    ee = np.concatenate([np.repeat(target[:1], 7, 0), target[:-7]])  # 7 rows behind
    assert command_lag_rows([ee], [target]) == 7
    assert command_lag_rows([target], [target]) == 0


def test_joint_actions_are_the_configuration_lag_rows_later_with_the_commanded_gripper():
    config = np.arange(5 * 14, dtype=float).reshape(5, 14)
    out = joint_actions(config, np.array([0, 0, 1, 1, 1.0]), lag=2)
    assert np.array_equal(out[:, :13], config[[2, 3, 4, 4, 4], :13])
    assert np.array_equal(out[:, 13], [0, 0, 1, 1, 1])


def test_joint_episodes_load_with_a_fitted_lag(demo_dataset):
    ee_eps = load_episodes(demo_dataset, HW)
    joint_eps = load_episodes(demo_dataset, HW, space=JOINT)
    assert [e.index for e in joint_eps] == [e.index for e in ee_eps] == list(range(2))
    lag = joint_eps[0].lag_rows
    assert 1 <= lag <= 25 and all(e.lag_rows == lag for e in joint_eps)
    for e_ee, e_j in zip(ee_eps, joint_eps, strict=True):
        assert e_j.state.shape == e_j.action.shape == (len(e_ee.state), 14)
        assert np.array_equal(e_j.action[:, 13], e_ee.action[:, 9])  # the commanded gripper
        assert np.array_equal(e_j.action[0, :13], e_j.state[lag, :13])
        assert e_j.images.keys() == e_ee.images.keys()


def test_raw_state_reads_what_each_space_observes():
    ee = EEPose.of((0.1, 0.2, 1.3), (1, 0, 0, 0), 1.0)
    bare = Observation(0.0, ee)
    assert np.array_equal(EE.raw_state(bare), ee.row())
    with pytest.raises(PolicyError, match="needs the base pose and joint angles"):
        JOINT.raw_state(bare)
    quat = np.array([0.99, 0.0, 0.1, 0.0]) / np.linalg.norm([0.99, 0.0, 0.1, 0.0])
    obs = Observation(0.0, ee, base_pos=np.ones(3), base_R=quat_to_matrix(quat), theta=np.ones(4))
    raw = JOINT.raw_state(obs)
    assert raw.shape == (12,) and np.allclose(raw[3:7], quat) and raw[11] == 1.0
    assert np.allclose(JOINT.to_policy(raw)[:3], 1.0) and JOINT.to_policy(raw).shape == (14,)
    assert np.allclose(EE.to_policy(ee.row()), to_policy(ee.row()))
    with pytest.raises(ValueError, match="unknown action space 'task'"):
        space("task")


@pytest.mark.slow
def test_a_joint_space_policy_trains_and_flies_through_the_ee_seam(demo_dataset, tmp_path):
    """Trained on the same demos, it observes the configuration, outputs configurations, and
    flies them as EE targets; the live autopilot's EE call refuses it by name."""
    from flyinghand.groundstation.autopilot.config import named_config
    from flyinghand.groundstation.autopilot.evaluate import evaluate
    from flyinghand.groundstation.autopilot.policy import ACTPolicy
    from flyinghand.groundstation.autopilot.train import train

    run = tmp_path / "joint"
    res = train(demo_dataset, run, named_config("tiny", space="joint"), 30, progress=False)
    assert set(res.group_l1) == {"base", "attitude", "joints", "gripper"}
    policy = ACTPolicy.load(run)
    assert policy.space is JOINT and policy.meta["command_lag_rows"] >= 1
    results = evaluate(
        policy, OVERFIT_TASK, 1, seed=OVERFIT_SEEDS[0], out=tmp_path / "e", videos=0, progress=False
    )
    assert results[0].duration_s > 1.0 and len(results[0].final_ee_pos) == 3
    from flyinghand.webui.autopilotpanel import load_policy

    with pytest.raises(PolicyError, match="acts in joint space; the autopilot flies EE-space"):
        load_policy(str(run))  # the station's Load button
    _, jpegs = recorded_rows(demo_dataset)
    with pytest.raises(PolicyError, match="acts in joint space; the live autopilot flies EE"):
        policy.predict({k.rsplit(".", 1)[-1]: j[0] for k, j in jpegs.items()}, np.zeros(8))
