"""What the policy sees and outputs, as vectors, and how camera frames become its input.

Rotation representation: the **6-D continuous representation** (Zhou et al. 2019) — the first
two columns of the rotation matrix, ``[R[:,0], R[:,1]]``. Quaternions have a sign ambiguity
(q and -q are one orientation: a regression target that jumps) and Euler angles wrap; the 6-D
form is continuous and maps back to SO(3) by Gram-Schmidt. Both the observation (measured EE
pose) and the action (target EE pose) are ``[x, y, z, r11, r21, r31, r12, r22, r32, gripper]``
(10 numbers); datasets store pose + quaternion (w, x, y, z) + gripper, converted here.
"""

from __future__ import annotations

import cv2
import numpy as np
from flyinghand.shared.rotations import matrix_to_quat, quat_to_matrix

POSE_DIM = 10
ACTION_GROUPS = {"position": slice(0, 3), "rotation": slice(3, 9), "gripper": slice(9, 10)}
"""The policy vector's parts, for losses reported per part (their scales differ: a mean over
all ten columns hides the position error behind the often constant rotation and gripper)."""
COLUMNS = ("x", "y", "z", "r11", "r21", "r31", "r12", "r22", "r32", "gripper")


def quat_to_6d(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 6)."""
    q = np.asarray(q, float)
    flat = q.reshape(-1, 4)
    out = np.empty((len(flat), 6))
    for i, qi in enumerate(flat):
        R = quat_to_matrix(qi)
        out[i] = np.concatenate([R[:, 0], R[:, 1]])
    return out.reshape(*q.shape[:-1], 6)


def rot6d_to_matrix(r: np.ndarray) -> np.ndarray:
    """(6,) -> (3, 3) by Gram-Schmidt (any 6 numbers give a rotation)."""
    a, b = np.asarray(r[:3], float), np.asarray(r[3:6], float)
    x = a / max(np.linalg.norm(a), 1e-9)
    b = b - x * (x @ b)
    y = b / max(np.linalg.norm(b), 1e-9)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def to_policy(pose_quat_grip: np.ndarray) -> np.ndarray:
    """(..., 8) [pos, quat, gripper] -> (..., 10) [pos, 6-D rotation, gripper]."""
    v = np.asarray(pose_quat_grip, float)
    return np.concatenate([v[..., :3], quat_to_6d(v[..., 3:7]), v[..., 7:8]], axis=-1)


def from_policy(v: np.ndarray) -> np.ndarray:
    """(..., 10) -> (..., 8) [pos, quat (w >= 0), gripper clipped to [0, 1]]."""
    v = np.asarray(v, float)
    flat = v.reshape(-1, POSE_DIM)
    out = np.empty((len(flat), 8))
    for i, r in enumerate(flat):
        out[i, :3] = r[:3]
        out[i, 3:7] = matrix_to_quat(rot6d_to_matrix(r[3:9]))
        out[i, 7] = min(max(r[9], 0.0), 1.0)
    return out.reshape(*v.shape[:-1], 8)


def camera_input(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """A decoded camera frame (H, W, 3) uint8 RGB -> the policy's input size ``hw`` (area
    averaging). The one resize both training and flight use, whatever stored the frame."""
    if rgb.shape[:2] == tuple(hw):
        return np.ascontiguousarray(rgb)
    return cv2.resize(rgb, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def decode_camera(jpeg: bytes, hw: tuple[int, int]) -> np.ndarray:
    """A camera's JPEG -> (H, W, 3) uint8 RGB at ``hw``: decoded at full size, then
    ``camera_input``. (A reduced-scale JPEG decode is cheaper, but its factor must come from
    the JPEG's own size: guessed from the camera's, it decoded a 60x80 training JPEG at 8x10
    and upsampled it while flight saw real 60x80 images.)"""
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("a camera frame is not a decodable JPEG")
    return camera_input(np.ascontiguousarray(bgr[:, :, ::-1]), hw)


def encode_camera(rgb: np.ndarray, quality: int = 90) -> bytes:
    """RGB -> JPEG (for datasets stored as video: frames are kept in memory as JPEG)."""
    ok, buf = cv2.imencode(
        ".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()
