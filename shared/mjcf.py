"""MJCF of the vehicle (and a small indoor scene), generated from ``VehicleParams``.

The arm bodies reproduce the DH chain exactly: body i's frame is DH frame i-1 rotated by its
hinge about z, and the next body sits at Tz(d_i) Tx(a_i) Rx(alpha_i). The ``ee`` body carries
the fixed tool rotation, so its frame is the paper's F_E; ``tests/test_mjcf.py`` checks it
against an independent FK.
"""

from __future__ import annotations

import numpy as np
from flyinghand.shared.kinematics import tool_rotation
from flyinghand.shared.rotations import Array, matrix_to_quat, rot_x
from flyinghand.shared.rotors import rotor_frames
from flyinghand.shared.vehicle import VehicleParams
from flyinghand.shared.world import WORLD_OBJECTS

# Collision groups: world <-> vehicle and world <-> arm collide; arm never collides with the
# base in the plant (the MPC keeps them apart with a constraint instead).
_WORLD = 'contype="1" conaffinity="1"'
_BASE = 'contype="2" conaffinity="1"'
_ARM = 'contype="4" conaffinity="1"'
_VISUAL = 'contype="0" conaffinity="0"'
JAW_HALF_THICKNESS = 0.004
GRIP_CONTACT = 'solref="0.004 1" solimp="0.95 0.99 0.001"'
"""Stiff contacts for the pads and what they grasp: with MuJoCo's default time constant a 30 g
object squeezed at several newtons sinks a centimetre into the pads and slips out."""
PAD_CENTRE_X = 0.06
"""The middle of the jaw pads along the tool's x axis (m): clear of the last link's end cap."""
JAWS = ("jaw_left", "jaw_right")
JAW_SQUEEZE = 0.01
"""A closed command drives each jaw this far past closed (m): what it holds is squeezed at the
servo's force limit instead of a force that depends on the object's width."""


def _v(x: Array | tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{float(v):.9g}" for v in x)


def _quat(R: Array) -> str:
    return _v(matrix_to_quat(R))


def _camera(name: str, pos: tuple[float, float, float], pitch_down: float, fovy: float) -> str:
    # MuJoCo cameras look along -z with +y up; this one looks along the body's +x, pitched down.
    s, c = np.sin(pitch_down), np.cos(pitch_down)
    return (
        f'<camera name="{name}" pos="{_v(pos)}" xyaxes="0 -1 0 {s:.9g} 0 {c:.9g}" '
        f'fovy="{fovy:.6g}"/>'
    )


def _arm_xml(p: VehicleParams) -> str:
    arm = p.arm
    cams = {c.body: c for c in p.cameras}
    xml = []
    for i in range(arm.n_joints):
        a, d = arm.dh_a[i], arm.dh_d[i]
        if i == 0:
            attrs = f'pos="{_v(arm.p_D)}" quat="{_quat(np.array(arm.R_BD))}"'
        else:
            prev = i - 1
            attrs = (
                f'pos="{_v([arm.dh_a[prev], 0.0, arm.dh_d[prev]])}" '
                f'quat="{_quat(rot_x(arm.dh_alpha[prev]))}"'
            )
        length = float(np.hypot(a, d))
        mass = arm.link_mass[i]
        if i == arm.n_joints - 1:
            # The last link's mass in vehicle.toml includes the gripper: the jaws carry their
            # share as bodies of their own, so the total stays the parameter file's.
            mass -= 2 * p.gripper.finger_mass
        geom = (
            f'<geom name="link{i + 1}" type="capsule" fromto="0 0 0 {_v([a, 0.0, d])}" '
            f'size="{arm.link_radius[i]}" mass="{mass:.6g}" rgba=".25 .25 .28 1" '
            f"{_ARM}/>"
            if length > 2 * arm.link_radius[i]
            else f'<geom name="link{i + 1}" type="sphere" size="{arm.link_radius[i] * 1.5}" '
            f'mass="{mass:.6g}" rgba=".25 .25 .28 1" {_ARM}/>'
        )
        xml.append(
            f'<body name="link{i + 1}" {attrs}>'
            f'<joint name="j{i + 1}" type="hinge" axis="0 0 1" '
            f'range="{arm.theta_min[i]} {arm.theta_max[i]}" armature="{arm.armature}" '
            f'damping="0.01"/>{geom}'
            f'<geom type="cylinder" size="{arm.link_radius[i] * 1.4} {arm.link_radius[i] * 1.2}" '
            f'mass="0" rgba=".1 .3 .6 1" {_VISUAL}/>'
        )
    n = arm.n_joints - 1
    ee_R = rot_x(arm.dh_alpha[n]) @ tool_rotation(arm)
    ee = [
        f'<body name="ee" pos="{_v([arm.dh_a[n], 0.0, arm.dh_d[n]])}" quat="{_quat(ee_R)}">',
        '<site name="ee" size="0.01" rgba="1 .3 .1 1"/>',
        f'<geom type="box" size="0.015 0.035 0.01" pos="-0.015 0 0" mass="0" '
        f'rgba=".8 .8 .8 1" {_VISUAL}/>',
    ]
    g = p.gripper
    for side, name in ((1, "left"), (-1, "right")):
        # A jaw slides along the tool's y axis; its qpos is the pad's inner face distance from
        # the tool axis (0 = closed).
        ee.append(
            f'<body name="jaw_{name}" pos="{PAD_CENTRE_X} 0 0">'
            f'<joint name="jaw_{name}" type="slide" axis="0 {side} 0" '
            f'range="0 {g.max_opening / 2}" '
            f'damping="{2 * np.sqrt(g.stiffness * g.finger_mass):.4g}" armature="0.005"/>'
            f'<geom name="jaw_{name}" type="box" size="0.02 {JAW_HALF_THICKNESS} 0.012" '
            f'pos="0 {side * JAW_HALF_THICKNESS} 0" mass="{g.finger_mass}" '
            f'friction="{g.friction} 0.1 0.001" condim="4" {GRIP_CONTACT} rgba=".8 .5 .1 1" '
            f"{_ARM}/></body>"
        )
    if "ee" in cams:
        c = cams["ee"]
        ee.append(_camera(c.name, c.pos, c.pitch_down, c.fovy_deg))
    ee.append("</body>")
    return "".join(xml) + "".join(ee) + "</body>" * arm.n_joints


def _base_xml(p: VehicleParams, base_pos: Array) -> str:
    b, r = p.base, p.rotors
    pos, rot, _ = rotor_frames(r)
    xml = [
        f'<body name="base" pos="{_v(base_pos)}">',
        '<freejoint name="base_free"/>',
        f'<inertial pos="{_v(b.com_offset)}" mass="{b.mass}" diaginertia="{_v(b.inertia_diag)}"/>',
        f'<geom name="body" type="box" size="{_v(b.body_half_extents)}" mass="0" '
        f'rgba=".15 .15 .17 1" {_BASE}/>',
        '<site name="imu" size="0.01"/>',
    ]
    for k in range(3):
        ang = 2 * np.pi * k / 3 + np.pi / 3
        foot = np.array([b.gear_radius * np.cos(ang), b.gear_radius * np.sin(ang), -b.gear_height])
        top = np.array([0.6 * foot[0], 0.6 * foot[1], -b.body_half_extents[2]])
        xml.append(
            f'<geom type="capsule" fromto="{_v(top)} {_v(foot)}" size="0.008" mass="0" '
            f'rgba=".3 .3 .3 1" {_VISUAL}/>'
        )
        xml.append(
            f'<geom name="foot{k}" type="sphere" pos="{_v(foot)}" size="0.015" mass="0" '
            f'friction="1 0.01 0.001" {_BASE}/>'
        )
    for i in range(r.count):
        xml.append(
            f'<geom type="capsule" fromto="0 0 0 {_v(pos[i])}" size="0.012" mass="0" '
            f'rgba=".2 .2 .2 1" {_VISUAL}/>'
        )
        color = ".8 .2 .2 .35" if i in (0, 1) else ".6 .6 .6 .35"
        xml.append(
            f'<site name="rotor{i}" pos="{_v(pos[i])}" quat="{_quat(rot[i])}" '
            f'type="cylinder" size="{r.prop_radius} 0.004" rgba="{color}"/>'
        )
    for c in p.cameras:
        if c.body == "base":
            xml.append(_camera(c.name, c.pos, c.pitch_down, c.fovy_deg))
    xml.append(_arm_xml(p))
    xml.append("</body>")
    return "".join(xml)


def _actuators_xml(p: VehicleParams) -> str:
    r, arm = p.rotors, p.arm
    _, _, spin = rotor_frames(r)
    xml = ["<actuator>"]
    for i in range(r.count):
        # Thrust along the rotor axis plus its drag torque; dyntype filter = first-order lag.
        xml.append(
            f'<general name="rotor{i}" site="rotor{i}" '
            f'gear="0 0 1 0 0 {spin[i] * r.torque_coefficient:.9g}" dyntype="filter" '
            f'dynprm="{r.time_constant}" ctrllimited="true" ctrlrange="0 {r.thrust_max}"/>'
        )
    for i in range(arm.n_joints):
        # Torque motors: the servo (delay, backlash, stiffness) runs in the twin's Python loop.
        t = arm.servo_max_torque[i]
        xml.append(
            f'<motor name="servo{i + 1}" joint="j{i + 1}" ctrllimited="true" ctrlrange="{-t} {t}"/>'
        )
    g = p.gripper
    for jaw in JAWS:
        xml.append(
            f'<position name="{jaw}" joint="{jaw}" kp="{g.stiffness}" '
            f'ctrlrange="{-JAW_SQUEEZE} {g.max_opening / 2}" '
            f'forcerange="{-g.max_force} {g.max_force}"/>'
        )
    xml.append("</actuator>")
    return "".join(xml)


def _scene_xml(task_xml: str | None) -> str:
    objects = (
        ""
        if task_xml is not None
        else "".join(
            f'<geom name="{o.name}" type="{o.shape}" pos="{_v(o.pos)}" size="{_v(o.size)}" '
            f'rgba="{_v(o.rgba)}" {_WORLD}/>'
            for o in WORLD_OBJECTS
        )
    )
    return (
        '<light pos="0 0 4" dir="0 0 -1" directional="true" diffuse=".7 .7 .7" castshadow="false"/>'
        f'<geom name="floor" type="plane" size="8 8 0.1" material="grid" {_WORLD}/>{objects}'
    )


def build_mjcf(
    params: VehicleParams,
    *,
    base_pos: Array | None = None,
    timestep: float = 0.002,
    scene: bool = True,
    task_xml: str | None = None,
) -> str:
    """MJCF text of the vehicle at ``base_pos`` (default: resting on its gear at the origin).

    ``task_xml`` (worldbody elements of a task's fixtures and objects) replaces the default
    room's furniture."""
    if base_pos is None:
        base_pos = np.array([0.0, 0.0, params.base.gear_height + 0.015])
    world = _scene_xml(task_xml) if scene else ""
    return (
        '<mujoco model="flyinghand"><compiler angle="radian" autolimits="true"/>'
        # Elliptic friction cones with a high impratio: a grasped object does not creep.
        f'<option timestep="{timestep}" integrator="implicitfast" cone="elliptic" '
        'impratio="10"/>'
        '<visual><quality shadowsize="0" offsamples="0"/><global offwidth="640" offheight="480"/>'
        '<headlight ambient=".35 .35 .35" diffuse=".5 .5 .5"/></visual>'
        '<asset><texture name="grid" type="2d" builtin="checker" rgb1=".82 .82 .84" '
        'rgb2=".68 .68 .7" width="256" height="256"/>'
        '<material name="grid" texture="grid" texrepeat="8 8" reflectance="0"/></asset>'
        f"<worldbody>{world}{_base_xml(params, np.asarray(base_pos, dtype=float))}"
        # After the vehicle: its free joint stays first in qpos, where the plant reads it.
        f"{task_xml if scene and task_xml else ''}</worldbody>"
        f"{_actuators_xml(params)}</mujoco>"
    )
