"""The MJCF's end effector must equal the DH forward kinematics to 1e-6 m."""

import mujoco
import numpy as np
from flyinghand.shared.kinematics import ee_pose_world
from flyinghand.shared.mjcf import build_mjcf
from flyinghand.shared.rotations import quat_to_matrix


def _random_quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def test_mjcf_ee_pose_equals_dh_fk(params):
    model = mujoco.MjModel.from_xml_string(build_mjcf(params))
    data = mujoco.MjData(model)
    ee = model.site("ee").id
    rng = np.random.default_rng(7)
    lo, hi = np.array(params.arm.theta_min), np.array(params.arm.theta_max)
    worst_p, worst_R = 0.0, 0.0
    for _ in range(200):
        pos = rng.uniform(-3, 3, 3)
        quat = _random_quat(rng)
        theta = rng.uniform(lo, hi)
        data.qpos[:3], data.qpos[3:7], data.qpos[7:11] = pos, quat, theta
        mujoco.mj_kinematics(model, data)
        T = ee_pose_world(params.arm, pos, quat_to_matrix(quat), theta)
        worst_p = max(worst_p, float(np.abs(data.site_xpos[ee] - T[:3, 3]).max()))
        worst_R = max(worst_R, float(np.abs(data.site_xmat[ee].reshape(3, 3) - T[:3, :3]).max()))
    assert worst_p < 1e-6
    assert worst_R < 1e-6


def test_mjcf_matches_pinocchio_free_of_our_code(params):
    """A second, independent check: build the DH chain in pinocchio and compare."""
    import pinocchio as pin

    arm = params.arm
    model = pin.Model()
    parent = 0
    placement = pin.SE3(np.array(arm.R_BD), np.array(arm.p_D))
    for i in range(arm.n_joints):
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"j{i + 1}")
        c, s = np.cos(arm.dh_alpha[i]), np.sin(arm.dh_alpha[i])
        Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        placement = pin.SE3(Rx, np.array([arm.dh_a[i], 0.0, arm.dh_d[i]]))
    model.addFrame(pin.Frame("dh4", parent, placement, pin.FrameType.OP_FRAME))
    data = model.createData()
    mj = mujoco.MjModel.from_xml_string(build_mjcf(params))
    md = mujoco.MjData(mj)
    rng = np.random.default_rng(3)
    for _ in range(50):
        theta = rng.uniform(arm.theta_min, arm.theta_max)
        pin.framesForwardKinematics(model, data, theta)
        p_pin = data.oMf[model.getFrameId("dh4")].translation
        md.qpos[:3], md.qpos[3:7], md.qpos[7:11] = 0.0, [1, 0, 0, 0], theta
        mujoco.mj_kinematics(mj, md)
        assert np.abs(md.site_xpos[mj.site("ee").id] - p_pin).max() < 1e-6


def test_ee_frame_is_world_aligned_at_default_pose(params):
    T = ee_pose_world(params.arm, np.zeros(3), np.eye(3), np.array(params.arm.theta_default))
    assert np.allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_world_objects_are_in_the_twin(params):
    from flyinghand.shared.world import WORLD_OBJECTS

    model = mujoco.MjModel.from_xml_string(build_mjcf(params))
    for o in WORLD_OBJECTS:
        g = model.geom(o.name)
        assert np.allclose(g.pos, o.pos) and np.allclose(g.size[: len(o.size)], o.size)
