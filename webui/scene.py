"""The 3D view: vehicle and arm posed from state, target gizmo, trails, the MPC horizon."""

from __future__ import annotations

from collections import deque

import numpy as np
import viser
from flyinghand.shared import messages as msg
from flyinghand.shared.kinematics import base_to_arm, dh_chain
from flyinghand.shared.rotations import Array, quat_to_matrix
from flyinghand.shared.rotors import rotor_frames
from flyinghand.shared.vehicle import VehicleParams
from flyinghand.shared.world import WORLD_OBJECTS

GIZMO_SCALE = 0.3
"""Length of the target gizmo's arrows (m)."""
TRAIL = 300
"""Points kept in the target and achieved EE trails (10 s at 30 Hz)."""


def _segments(points: Array) -> Array:
    """(N, 3) polyline -> (N-1, 2, 3) segments for add_line_segments."""
    p = np.asarray(points, dtype=np.float32)
    if len(p) < 2:
        p = np.zeros((2, 3), np.float32)
    return np.stack([p[:-1], p[1:]], axis=1)


def arm_points(params: VehicleParams, base_pos: Array, base_R: Array, theta: Array) -> Array:
    """World positions of the arm mount and DH frames 1..4 (for drawing the links)."""
    T_WB = np.eye(4)
    T_WB[:3, :3], T_WB[:3, 3] = base_R, base_pos
    T_WD = T_WB @ base_to_arm(params.arm)
    return np.array([(T_WD @ T)[:3, 3] for T in dh_chain(params.arm, theta)])


class VehicleScene:
    def __init__(self, scene: viser.SceneApi, params: VehicleParams, workspace: tuple) -> None:
        self.params = params
        self.scene = scene
        scene.set_up_direction("+z")
        # Shadows cost ~20x in software WebGL (browsers without a GPU, CI) for nothing an
        # operator needs; the environment map is lighting only, kept off for the same reason.
        scene.configure_default_lights(True, cast_shadow=False)
        scene.configure_environment_map(None)
        # Without the environment map, faces away from the default lights render black.
        scene.add_light_hemisphere(
            "/hemisphere", sky_color=(255, 255, 255), ground_color=(120, 120, 130), intensity=1.2
        )
        scene.add_grid("/floor", width=8.0, height=8.0, cell_size=0.5, position=(0, 0, 0))
        lo, hi = (np.array(v, float) for v in workspace)
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        edges = [
            (0, 1),
            (2, 3),
            (4, 5),
            (6, 7),
            (0, 2),
            (1, 3),
            (4, 6),
            (5, 7),
            (0, 4),
            (1, 5),
            (2, 6),
            (3, 7),
        ]
        scene.add_line_segments(
            "/workspace",
            np.array([[corners[a], corners[b]] for a, b in edges], np.float32),
            colors=(120, 120, 120),
            thickness=2.0,
            thickness_units="screen",
        )
        for o in WORLD_OBJECTS:
            colour = tuple(int(255 * c) for c in o.rgba[:3])
            if o.shape == "box":
                scene.add_box(
                    f"/world/{o.name}",
                    dimensions=tuple(2 * v for v in o.size),
                    color=colour,
                    position=o.pos,
                )
            else:
                scene.add_cylinder(  # along z, as in MuJoCo
                    f"/world/{o.name}",
                    radius=o.size[0],
                    height=2 * o.size[1],
                    color=colour,
                    position=o.pos,
                )
        half = np.array(params.base.body_half_extents)
        self.base = scene.add_frame("/vehicle", axes_length=0.25, axes_radius=0.008)
        scene.add_box("/vehicle/body", dimensions=tuple(2 * half), color=(60, 60, 70))
        positions, _, _ = rotor_frames(params.rotors)
        for i, rotor in enumerate(positions):
            scene.add_icosphere(
                f"/vehicle/rotor{i}",
                radius=params.rotors.prop_radius / 2,
                position=tuple(float(v) for v in rotor),
                color=(200, 120, 40),
            )
        self.arm = scene.add_line_segments(
            "/arm", _segments(np.zeros((5, 3))), colors=(230, 230, 230), thickness=0.02
        )
        self.ee = scene.add_frame("/ee", axes_length=0.1, axes_radius=0.006)
        self.target_trail = scene.add_line_segments(
            "/trail/target", _segments(np.zeros((2, 3))), colors=(255, 80, 80), thickness=0.006
        )
        self.achieved_trail = scene.add_line_segments(
            "/trail/achieved", _segments(np.zeros((2, 3))), colors=(80, 200, 255), thickness=0.006
        )
        self.horizon = scene.add_line_segments(
            "/trail/horizon", _segments(np.zeros((2, 3))), colors=(120, 255, 120), thickness=0.01
        )
        self._targets: deque[Array] = deque(maxlen=TRAIL)
        self._achieved: deque[Array] = deque(maxlen=TRAIL)

    def show_state(self, state: msg.VehicleState) -> None:
        R = quat_to_matrix(np.array(state.base_quat))
        self.base.position = state.base_pos
        self.base.wxyz = state.base_quat
        self.arm.points = _segments(
            arm_points(self.params, np.array(state.base_pos), R, np.array(state.theta))
        )
        self.ee.position, self.ee.wxyz = state.ee_pos, state.ee_quat
        self._achieved.append(np.array(state.ee_pos))
        self.achieved_trail.points = _segments(np.array(self._achieved))

    def show_commanded(self, pos: Array) -> None:
        self._targets.append(np.array(pos, float))
        self.target_trail.points = _segments(np.array(self._targets))

    def show_horizon(self, telemetry: msg.Telemetry) -> None:
        if len(telemetry.predicted_ee) >= 2:
            self.horizon.points = _segments(np.array(telemetry.predicted_ee))
