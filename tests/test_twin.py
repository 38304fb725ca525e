"""The twin's physics and sensors behave like the vehicle they stand for."""

import cv2
import numpy as np
import pytest
from flyinghand.onboard.backend import Actuation
from flyinghand.onboard.clock import LockstepClock
from flyinghand.onboard.twin.disturbances import DisturbanceConfig
from flyinghand.onboard.twin.plant import Plant
from flyinghand.onboard.twin.twin import TwinBackend, TwinConfig


def _hover_actuation(params, theta=None):
    f = params.hover_thrust_per_rotor
    return Actuation(
        armed=True,
        rotor_thrusts=np.full(6, f),
        wrench=np.zeros(6),
        theta_cmd=np.array(params.arm.theta_default if theta is None else theta),
    )


def test_resting_on_the_ground_stays_put(params):
    clock = LockstepClock(0.01)
    twin = TwinBackend(
        params, clock, TwinConfig(cameras=False, disturbances=DisturbanceConfig.none())
    )
    twin.connect()
    z0 = twin.read().base_pos[2]
    zs = []
    for _ in range(100):
        clock.wait_next_tick()
        zs.append(twin.read().base_pos[2])
    assert abs(zs[-1] - z0) < 0.02  # settles into the contact
    assert abs(zs[-1] - zs[49]) < 1e-3  # and then stays
    assert not twin.crashed()


def test_rotor_lag_is_first_order_with_the_configured_time_constant(params):
    plant = Plant(params, base_pos=np.array([0, 0, 2.0]))
    plant.command(
        armed=True, rotor_thrusts=np.full(6, 10.0), theta_cmd=plant.theta_cmd, gripper=0.0
    )
    tau = params.rotors.time_constant
    steps = int(round(tau / plant.model.opt.timestep))
    for _ in range(steps):
        plant.step()
    # After one time constant a first-order lag reaches 1 - 1/e of the step.
    assert plant.data.act[0] / 10.0 == pytest.approx(1 - np.exp(-1), abs=0.03)


def test_servo_follows_with_first_order_delay(params):
    plant = Plant(params, base_pos=np.array([0, 0, 2.0]))
    plant.model.opt.gravity[:] = 0  # isolate the servo from the falling base
    theta0 = plant.theta.copy()
    cmd = theta0 + np.array([0.0, 0.0, 0.0, 0.3])  # the light wrist joint
    plant.command(armed=False, rotor_thrusts=np.zeros(6), theta_cmd=cmd, gripper=0.0)
    beta = params.arm.servo_time_constant[3]
    for _ in range(int(round(beta / plant.model.opt.timestep))):
        plant.step()
    frac = (plant.theta[3] - theta0[3]) / 0.3
    # Delay beta plus a short mechanical lag: between 40 % and 63 % after one beta.
    assert 0.40 < frac < 0.66
    for _ in range(int(round(8 * beta / plant.model.opt.timestep))):
        plant.step()
    # Settles within the gear's play of the command.
    assert abs(plant.theta[3] - cmd[3]) <= params.arm.backlash / 2 + 2e-3


def test_backlash_leaves_a_dead_zone(params):
    plant = Plant(params, base_pos=np.array([0, 0, 2.0]))
    plant.model.opt.gravity[:] = 0
    theta = plant.theta.copy()
    small = theta + np.array([0, 0, 0, 0.3 * params.arm.backlash])  # inside the play
    plant.command(armed=False, rotor_thrusts=np.zeros(6), theta_cmd=small, gripper=0.0)
    for _ in range(500):
        plant.step()
    assert abs(plant.theta[3] - theta[3]) < 1e-3


def test_hover_thrust_holds_the_nominal_vehicle(params):
    clock = LockstepClock(0.01)
    twin = TwinBackend(
        params,
        clock,
        TwinConfig(start="hover", cameras=False, disturbances=DisturbanceConfig.none()),
    )
    twin.connect()
    z0 = twin.read().base_pos[2]
    for _ in range(20):  # 0.2 s open loop
        twin.write(_hover_actuation(params))
        clock.wait_next_tick()
        m = twin.read()
    # The arm's moment tips it slowly, but vertically it hangs within a few centimetres.
    assert abs(m.base_pos[2] - z0) < 0.03


def test_seeds_are_deterministic_and_differ(params):
    def plant_mass(seed):
        t = TwinBackend(params, LockstepClock(0.01), TwinConfig(seed=seed, cameras=False))
        return t.plant_params.base.mass, t.mocap_latency

    assert plant_mass(1) == plant_mass(1)
    assert plant_mass(1) != plant_mass(2)
    m, lat = plant_mass(1)
    assert abs(m / params.base.mass - 1) <= 0.10
    assert 0.005 <= lat <= 0.015


def test_encoders_are_quantised_and_mocap_is_noisy(params):
    clock = LockstepClock(0.01)
    twin = TwinBackend(params, clock, TwinConfig(start="hover", cameras=False))
    twin.connect()
    m = twin.read()
    step = 2 * np.pi / params.arm.encoder_counts_per_rev
    assert np.allclose(m.theta / step, np.round(m.theta / step), atol=1e-9)
    assert 0 < np.abs(m.base_pos - twin.plant.base_pos).max() < 0.01


def test_cameras_render_640x480_jpeg_at_the_configured_rate(params):
    clock = LockstepClock(0.01)
    twin = TwinBackend(
        params, clock, TwinConfig(start="hover", camera_rate_hz=25.0, threaded_cameras=False)
    )
    twin.connect()
    counts = {"base": 0, "ee": 0}
    last = {}
    try:
        for _ in range(100):  # 1 s
            twin.write(_hover_actuation(params))
            clock.wait_next_tick()
            twin.read()
            for f in twin.read_cameras():
                counts[f.camera] += 1
                last[f.camera] = f
    finally:
        twin.close()
    # 1 s at 25 Hz: frames at t = 0, 0.04, ..., 1.0.
    assert counts == {"base": 26, "ee": 26}
    for f in last.values():
        img = cv2.imdecode(np.frombuffer(f.jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (480, 640, 3)
        assert img.std() > 5  # a real picture, not a blank frame


def test_lockstep_advances_exactly_one_period_per_tick(params):
    clock = LockstepClock(0.01)
    twin = TwinBackend(params, clock, TwinConfig(start="hover", cameras=False))
    twin.connect()
    for _ in range(37):
        twin.write(_hover_actuation(params))
        clock.wait_next_tick()
        m = twin.read()
    assert twin.plant.time == pytest.approx(0.37, abs=1e-9)
    assert m.stamp == pytest.approx(0.37)


def _grip(plant, gripper: float, steps: int = 150) -> None:
    plant.command(
        armed=False, rotor_thrusts=np.zeros(6), theta_cmd=plant.theta_cmd, gripper=gripper
    )
    for _ in range(steps):
        plant.step()


def test_the_jaws_open_close_and_report_their_closure(params):
    plant = Plant(params)
    assert plant.gripper == pytest.approx(0.0, abs=1e-6)
    _grip(plant, 1.0)
    assert plant.gripper == pytest.approx(1.0, abs=1e-3)
    # In between, the jaw servos' set-point runs linearly from open to JAW_SQUEEZE past shut.
    from flyinghand.shared.mjcf import JAW_SQUEEZE

    half = params.gripper.max_opening / 2
    _grip(plant, 0.5)
    assert plant.gripper == pytest.approx(1 - (0.5 * half - 0.5 * JAW_SQUEEZE) / half, abs=0.01)
    _grip(plant, 0.0)
    assert plant.gripper == pytest.approx(0.0, abs=0.02)


def test_a_held_peg_stops_the_jaws_and_stays_in_them(params):
    twin = TwinBackend(
        params,
        LockstepClock(0.01),
        TwinConfig(start="hover", cameras=False, task="peg_in_hole", task_seed=0),
    )
    twin.connect()
    plant = twin.plant
    offset0 = plant.ee_R.T @ (plant.data.body("peg").xpos - plant.ee_pos)
    # Hold the vehicle still (fixed base pose each step) and let gravity pull on the peg.
    base = plant.data.qpos[:7].copy()
    for _ in range(500):  # 1 s
        plant.step()
        plant.data.qpos[:7] = base
        plant.data.qvel[:6] = 0.0
    offset = plant.ee_R.T @ (plant.data.body("peg").xpos - plant.ee_pos)
    # 20 mm peg in jaws that close to 0: the closure reading stops at ~75 %.
    assert 0.7 < plant.gripper < 0.8
    assert np.linalg.norm(offset - offset0) < 0.01
    twin.close()


def test_a_crash_names_what_touched(params):
    plant = Plant(params, base_pos=np.array([0.0, 0.0, 0.02]))  # body sunk into the floor
    assert plant.crash_reason() is not None and "touched floor" in plant.crash_reason()
