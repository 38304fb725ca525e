"""The twin's physics: MuJoCo rigid bodies, rotors with lag and ground effect, servo-driven arm.

The arm servos are simulated as real position servos: a motor angle that follows the command
with a first-order delay beta, driving the link through a stiff gear with a backlash dead zone
(plus viscous damping). MuJoCo computes the arm's dynamics and its reaction on the base.
"""

from __future__ import annotations

import mujoco
import numpy as np
from flyinghand.shared.mjcf import JAW_SQUEEZE, JAWS, build_mjcf
from flyinghand.shared.rotations import Array
from flyinghand.shared.vehicle import VehicleParams


def _dead_zone(x: Array, half_width: float) -> Array:
    return np.sign(x) * np.maximum(np.abs(x) - half_width, 0.0)


class Plant:
    def __init__(
        self,
        params: VehicleParams,
        *,
        base_pos: Array | None = None,
        theta0: Array | None = None,
        timestep: float = 0.002,
        task_xml: str | None = None,
    ) -> None:
        self.params = params
        self.xml = build_mjcf(params, base_pos=base_pos, timestep=timestep, task_xml=task_xml)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.n_rotors = params.rotors.count
        self._joint_qpos = np.array([m.jnt_qposadr[m.joint(f"j{i + 1}").id] for i in range(4)])
        self._joint_dof = np.array([m.jnt_dofadr[m.joint(f"j{i + 1}").id] for i in range(4)])
        self._rotor_sites = np.array([m.site(f"rotor{i}").id for i in range(self.n_rotors)])
        self._base_body = m.body("base").id
        self._jaw_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in JAWS])
        self._jaw_act = np.array([m.actuator(j).id for j in JAWS])
        self._servo_act = np.array([m.actuator(f"servo{i + 1}").id for i in range(4)])
        self._half_open = params.gripper.max_opening / 2
        # Geoms that may touch the world without it being a crash: landing feet and jaw pads.
        self._allowed_contact = {
            g for g in range(m.ngeom) if (m.geom(g).name or "").startswith(("foot", "jaw_"))
        }
        self._vehicle_geoms = {
            g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == self._base_body
        }
        self.theta_cmd = np.array(params.arm.theta_default if theta0 is None else theta0, float)
        self.data.qpos[self._joint_qpos] = self.theta_cmd
        self.motor_angle = self.theta_cmd.copy()
        self.servo_offset = np.zeros(4)
        """Servo zero-calibration error (rad): the servo drives to theta_cmd + offset."""
        self.gripper_cmd = 0.0
        self.data.qpos[self._jaw_qpos] = self._half_open
        self.data.ctrl[self._jaw_act] = self._half_open
        self.wind_force = np.zeros(3)
        self.armed = False
        mujoco.mj_forward(m, self.data)
        self._kp = np.array(params.arm.servo_stiffness)
        self._tau_max = np.array(params.arm.servo_max_torque)
        self._beta = np.array(params.arm.servo_time_constant)
        self._max_step = np.array(params.arm.servo_max_speed) * self.model.opt.timestep
        self._dt_over_beta = self.model.opt.timestep / self._beta
        self._radius = params.rotors.prop_radius
        self._half_play = params.arm.backlash / 2
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, self.data, M)
        inertia = M[self._joint_dof, self._joint_dof]
        self._kv = 2 * params.arm.servo_damping_ratio * np.sqrt(self._kp * inertia)

    # --- state -----------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def base_pos(self) -> Array:
        return self.data.qpos[0:3].copy()

    @property
    def base_quat(self) -> Array:
        return self.data.qpos[3:7].copy()

    @property
    def base_lin_vel(self) -> Array:
        return self.data.qvel[0:3].copy()  # world frame for a free joint

    @property
    def base_ang_vel(self) -> Array:
        return self.data.qvel[3:6].copy()  # body frame for a free joint

    @property
    def theta(self) -> Array:
        return self.data.qpos[self._joint_qpos].copy()

    @property
    def gripper(self) -> float:
        """Jaw closure as the servo reports it: 0 open, 1 closed (mean of the two jaws)."""
        opening = float(np.mean(self.data.qpos[self._jaw_qpos]))
        return float(np.clip(1.0 - opening / self._half_open, 0.0, 1.0))

    def close_jaws_on(self, half_width: float) -> None:
        """Start with the jaws closed on an object ``half_width`` (m) wide each side, squeezing
        (a task that begins with the object in hand)."""
        self.gripper_cmd = 1.0
        self.data.qpos[self._jaw_qpos] = half_width
        self.data.ctrl[self._jaw_act] = -JAW_SQUEEZE
        mujoco.mj_forward(self.model, self.data)

    @property
    def ee_pos(self) -> Array:
        return self.data.site("ee").xpos.copy()

    @property
    def ee_R(self) -> Array:
        return self.data.site("ee").xmat.reshape(3, 3).copy()

    def set_base_pose(self, pos: Array, quat: Array) -> None:
        self.data.qpos[0:3] = pos
        self.data.qpos[3:7] = quat
        self.data.qvel[:] = 0
        mujoco.mj_forward(self.model, self.data)

    def settle_rotors(self, thrust: float | Array) -> None:
        """Spin the rotors up to ``thrust`` (N, scalar or per rotor) instantly, for a hover
        start."""
        self.data.act[: self.n_rotors] = thrust
        self.data.ctrl[: self.n_rotors] = thrust

    # --- commands --------------------------------------------------------------------------
    def command(
        self, *, armed: bool, rotor_thrusts: Array, theta_cmd: Array, gripper: float
    ) -> None:
        self.armed = armed
        lo, hi = 0.0, self.params.rotors.thrust_max
        thrust = np.clip(rotor_thrusts, lo, hi) if armed else np.zeros(self.n_rotors)
        self.data.ctrl[: self.n_rotors] = thrust
        lo_q, hi_q = np.array(self.params.arm.theta_min), np.array(self.params.arm.theta_max)
        self.theta_cmd = np.clip(theta_cmd, lo_q, hi_q)
        self.gripper_cmd = float(np.clip(gripper, 0.0, 1.0))

    # --- integration -----------------------------------------------------------------------
    def step(self) -> None:
        m, d = self.model, self.data
        # Servo: motor angle follows the command with delay beta; the link follows the motor
        # through the gear's dead zone.
        target = self.theta_cmd + self.servo_offset
        step = (target - self.motor_angle) * self._dt_over_beta
        self.motor_angle += np.clip(step, -self._max_step, self._max_step)
        q = d.qpos[self._joint_qpos]
        qd = d.qvel[self._joint_dof]
        torque = self._kp * _dead_zone(self.motor_angle - q, self._half_play) - self._kv * qd
        d.ctrl[self._servo_act] = np.clip(torque, -self._tau_max, self._tau_max)
        # Jaw servo set-point: open .. JAW_SQUEEZE past closed, so a held object is squeezed.
        g = self.gripper_cmd
        d.ctrl[self._jaw_act] = (1.0 - g) * self._half_open - g * JAW_SQUEEZE
        # External forces on the base, at its centre of mass: wind, and the ground effect's
        # extra thrust per rotor (applied at the rotor, so it also makes a moment). All six
        # rotors at once: a Python loop over them cost 4x MuJoCo's own step.
        thrust = d.act[: self.n_rotors]
        at = d.site_xpos[self._rotor_sites]
        height = np.maximum(at[:, 2], self._radius / 2)  # floor at z = 0
        gain = 1.0 / (1.0 - (self._radius / (4.0 * height)) ** 2) - 1.0
        extra = np.where((thrust > 0) & (gain > 1e-4), gain * thrust, 0.0)
        force = extra[:, None] * d.site_xmat[self._rotor_sites][:, 2::3]  # rotor z axes
        com = d.xipos[self._base_body]
        d.xfrc_applied[self._base_body, :3] = self.wind_force + force.sum(axis=0)
        r = at - com
        d.xfrc_applied[self._base_body, 3] = r[:, 1] @ force[:, 2] - r[:, 2] @ force[:, 1]
        d.xfrc_applied[self._base_body, 4] = r[:, 2] @ force[:, 0] - r[:, 0] @ force[:, 2]
        d.xfrc_applied[self._base_body, 5] = r[:, 0] @ force[:, 1] - r[:, 1] @ force[:, 0]
        mujoco.mj_step(m, d)

    def crashed(self) -> bool:
        return self.crash_reason() is not None

    def crash_reason(self) -> str | None:
        """Why this state is a crash — the vehicle's body or arm links touching anything (its
        feet and jaw pads may), or flipped over — or None."""
        R = self.data.xmat[self._base_body].reshape(3, 3)
        if R[2, 2] < 0.3:
            return "flipped over"
        m, d = self.model, self.data
        for k in range(d.ncon):
            c = d.contact[k]
            for g, other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                if g in self._vehicle_geoms and g not in self._allowed_contact:
                    return f"{_geom_name(m, g)} touched {_geom_name(m, other)}"
        return None


def _geom_name(m: mujoco.MjModel, g: int) -> str:
    return m.geom(g).name or f"geom {g} of body {m.body(m.geom_bodyid[g]).name!r}"
