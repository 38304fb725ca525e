"""L1 adaptation: the sign and units of the estimate, and convergence on known disturbances."""

import numpy as np
import pytest
from flyinghand.onboard.estimator import StateEstimate
from flyinghand.onboard.l1 import L1Adaptation, L1Config, _gain
from flyinghand.onboard.twin.plant import Plant
from flyinghand.shared.kinematics import arm_mass_moment
from flyinghand.shared.vehicle import GRAVITY

DT = 0.01


def _estimate(pos, vel, theta, w=None):
    w = np.zeros(3) if w is None else w
    return StateEstimate(0.0, pos, np.eye(3), vel, w, theta, 0.0, np.zeros(3), np.eye(3))


def _fly_point_mass(params, force_ext, *, compensate: bool, sign: float = 1.0):
    """A level vehicle as a point mass with a PD position loop (the "inner" controller)."""
    l1 = L1Adaptation(params, L1Config(actuator_lag=False, joints=False))
    m = params.total_mass
    theta = np.array(params.arm.theta_default)
    c = arm_mass_moment(params.arm, theta)
    hover_torque = -np.cross(c, np.array([0.0, 0.0, -GRAVITY]))
    pos, vel = np.zeros(3), np.zeros(3)
    l1.reset(_estimate(pos, vel, theta))
    for _ in range(1000):  # 10 s
        est = _estimate(pos, vel, theta)
        l1.adapt(est, DT)
        f = m * (-4.0 * pos - 4.0 * vel + np.array([0.0, 0.0, GRAVITY]))
        wrench = np.concatenate([f, hover_torque])
        if compensate:
            applied, _ = l1.compensate(wrench, theta, np.eye(3))
            applied = wrench + sign * (applied - wrench)
        else:
            applied = wrench
        l1.predict(est, applied, theta, DT)
        acc = (applied[:3] + force_ext) / m - np.array([0.0, 0.0, GRAVITY])
        vel = vel + DT * acc
        pos = pos + DT * vel
    return l1, pos


def test_adaptation_gain_is_the_piecewise_constant_law():
    a = -5.0
    e = np.exp(a * DT)
    # -(e^{a dt} - 1)^-1 a e^{a dt}: negative, about -1/dt for small a dt.
    assert _gain(a, DT) == pytest.approx(-a * e / (e - 1))
    assert _gain(a, DT) == pytest.approx(-1 / DT, rel=0.05)


def test_force_estimate_converges_to_plus_the_disturbance_and_subtracting_it_helps(params):
    f_ext = np.array([3.0, 0.0, 0.0])
    l1, pos_l1 = _fly_point_mass(params, f_ext, compensate=True)
    _, pos_none = _fly_point_mass(params, f_ext, compensate=False)
    _, pos_added = _fly_point_mass(params, f_ext, compensate=True, sign=-1.0)
    # Units: the estimate is a force in newtons (M times the acceleration law), sign +. The
    # piecewise-constant law lags one period, so it settles at e^{a_v dt} of the disturbance.
    settled = np.exp(L1Config().a_v * DT) * f_ext
    assert l1.s.force_W == pytest.approx(settled, abs=0.02)
    err_none, err_l1, err_added = (abs(p[0]) for p in (pos_none, pos_l1, pos_added))
    assert err_l1 < 0.1 * err_none  # tau* = tau - tau_hat removes the offset ...
    assert err_added > 1.8 * err_none  # ... adding it, as printed in the paper, doubles it


def _servo_error(params, *, use_l1: bool) -> np.ndarray:
    plant = Plant(params, base_pos=np.array([0.0, 0.0, 2.0]))
    plant.model.opt.gravity[:] = 0  # the base floats; isolate the servo loop
    plant.servo_offset = np.array([0.02, -0.03, 0.01, 0.02])  # the paper's d
    l1 = L1Adaptation(params, L1Config(base=False))

    def est():
        return _estimate(plant.base_pos, plant.base_lin_vel, plant.theta, plant.base_ang_vel)

    l1.reset(est())
    goal = np.array(params.arm.theta_default) + np.array([0.2, -0.2, 0.1, 0.3])
    for _ in range(1000):
        e = est()
        l1.adapt(e, DT)
        cmd = goal - l1.s.d_theta if use_l1 else goal
        l1.predict(e, np.zeros(6), cmd, DT)
        plant.command(armed=False, rotor_thrusts=np.zeros(6), theta_cmd=cmd, gripper=0.0)
        for _ in range(5):
            plant.step()
    return np.abs(plant.theta - goal)


def test_joint_estimate_removes_a_servo_offset(params):
    without = _servo_error(params, use_l1=False)
    with_l1 = _servo_error(params, use_l1=True)
    assert without.max() > 0.015  # the offset shows without adaptation
    # Gone down to the gear's play: unloaded, a link rests anywhere within +-half the backlash.
    assert with_l1.max() < 0.5 * params.arm.backlash + 1e-3
    assert with_l1.max() < 0.2 * without.max()
