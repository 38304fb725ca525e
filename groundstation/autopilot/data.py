"""Training samples from a LeRobotDataset: (both images, measured EE pose) -> the next K
commanded EE targets.

Every kept episode is loaded into memory once. Camera frames go through the very function
flight uses (``features.decode_camera`` on the recorder's own JPEGs; ``camera_input`` on frames
decoded from the MP4s), so a training sample's tensors equal flight's for the same frame. At a
small model resolution they are kept decoded (60x80: 14 kB a frame); at a large one the
camera's own JPEGs are kept (a video dataset's frames re-encoded once, quality 95) and decoded
per sample. Sample t of an episode: images and state at row t; the action chunk is rows
t .. t+K-1, padded with the last row and masked (``is_pad``) past the episode's end.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from flyinghand.groundstation.autopilot.features import (
    camera_input,
    decode_camera,
    encode_camera,
    to_policy,
)
from flyinghand.groundstation.autopilot.spaces import (
    EE,
    JOINT,
    Space,
    command_lag_rows,
    joint_actions,
)
from flyinghand.groundstation.dataset.layout import (
    EPISODES_PATH,
    DatasetError,
    data_path,
    read_info,
    video_path,
)
from flyinghand.groundstation.dataset.video import read_frames

ACTION_KEY = "action"
STATE_KEY = "observation.state"
BASE_KEY = "observation.base_pose"
JOINTS_KEY = "observation.joints"


@dataclass
class Episode:
    index: int
    state: np.ndarray
    """(N, 10) measured EE pose (policy representation)."""
    action: np.ndarray
    """(N, 10) commanded EE target."""
    images: dict[str, np.ndarray | list[bytes]]
    """camera key -> (N, H, W, 3) uint8 frames at the model's resolution, or N JPEGs (any
    size) decoded per sample (``image``)."""
    lag_rows: int = 0
    """Joint space: the command lag its actions are read at (``spaces.command_lag_rows``)."""

    def image(self, key: str, t: int, hw: tuple[int, int]) -> np.ndarray:
        frames = self.images[key]
        return decode_camera(frames[t], hw) if isinstance(frames, list) else frames[t]


KEEP_DECODED_BYTES = 120 * 160 * 3
"""Frames up to this size are kept decoded in memory; larger ones as JPEG."""


def camera_keys(root: Path) -> list[str]:
    feats = read_info(root)["features"]
    return sorted(k for k, f in feats.items() if f["dtype"] in ("video", "image"))


def load_episodes(
    root: str | Path,
    hw: tuple[int, int],
    episodes: list[int] | None = None,
    space: Space = EE,
) -> list[Episode]:
    """The episodes' state and action in ``space``'s representation, with their frames."""
    root = Path(root)
    if not (root / EPISODES_PATH).exists():
        raise DatasetError(f"{root} is not a dataset: {EPISODES_PATH} is missing")
    info = read_info(root)
    rows = pq.read_table(root / EPISODES_PATH).to_pylist()
    wanted = [r["episode_index"] for r in rows] if episodes is None else episodes
    have = {r["episode_index"] for r in rows}
    missing = sorted(set(wanted) - have)
    if missing:
        raise DatasetError(f"episodes {missing} are not in {root}")
    cams = camera_keys(root)
    if not cams:
        raise DatasetError(f"{root} has no camera features: ACT needs images")
    decoded = hw[0] * hw[1] * 3 <= KEEP_DECODED_BYTES
    keys = (ACTION_KEY, STATE_KEY) + ((BASE_KEY, JOINTS_KEY) if space is JOINT else ())
    out: list[Episode] = []
    ee_pos: list[np.ndarray] = []  # measured, for the joint space's command lag
    for idx in wanted:
        table = pq.read_table(data_path(root, idx))
        for key in keys:
            if key not in table.column_names:
                raise DatasetError(f"{data_path(root, idx)} has no {key} column")
        columns = {k: np.array(table.column(k).to_pylist(), float) for k in keys}
        if not all(np.all(np.isfinite(v)) for v in columns.values()):
            raise DatasetError(f"episode {idx}: non-finite values in {', '.join(keys)}")
        action, state = columns[ACTION_KEY], columns[STATE_KEY]
        images: dict[str, np.ndarray | list[bytes]] = {}
        for key in cams:
            if info["features"][key]["dtype"] == "image":
                blobs = [v["bytes"] for v in table.column(key).to_pylist()]
                images[key] = np.stack([decode_camera(b, hw) for b in blobs]) if decoded else blobs
            else:
                frames = read_frames(video_path(root, key, idx))
                if len(frames) != len(action):
                    raise DatasetError(
                        f"episode {idx}: {key} has {len(frames)} frames for {len(action)} rows"
                    )
                small = [camera_input(f, hw) for f in frames]
                images[key] = (
                    np.stack(small) if decoded else [encode_camera(f, quality=95) for f in small]
                )
        if space is JOINT:  # converted below, once the lag is known over every episode
            raw = np.concatenate([columns[BASE_KEY], columns[JOINTS_KEY], state[:, 7:8]], 1)
            out.append(Episode(idx, space.to_policy(raw), action, images))
            ee_pos.append(state[:, :3])
        else:
            out.append(Episode(idx, to_policy(state), to_policy(action), images))
    if space is JOINT and out:
        lag = command_lag_rows(ee_pos, [e.action[:, :3] for e in out])
        for e in out:
            e.action, e.lag_rows = joint_actions(e.state, e.action[:, 7], lag), lag
    return out


def split_episodes(indices: list[int], val_fraction: float, seed: int) -> tuple[list, list]:
    """Validation by whole episodes (frames of one episode are near-duplicates: a frame split
    would validate on the training set). Fewer than 5 episodes: no validation split."""
    if len(indices) < 5 or val_fraction <= 0:
        return list(indices), []
    rng = np.random.default_rng(seed)
    order = [int(i) for i in rng.permutation(indices)]  # Python ints: they go into train.json
    n_val = max(1, round(val_fraction * len(indices)))
    return sorted(order[n_val:]), sorted(order[:n_val])


class ChunkDataset(torch.utils.data.Dataset):
    """Every row of every episode is a sample."""

    def __init__(self, episodes: list[Episode], chunk: int, hw: tuple[int, int]) -> None:
        if not episodes:
            raise ValueError("no episodes to sample from")
        self.episodes, self.chunk, self.hw = episodes, chunk, hw
        self.cams = sorted(episodes[0].images)
        self.index = [(e, t) for e in range(len(episodes)) for t in range(len(episodes[e].action))]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        e, t = self.index[i]
        ep = self.episodes[e]
        n = len(ep.action)
        rows = np.minimum(np.arange(t, t + self.chunk), n - 1)
        images = np.stack([ep.image(c, t, self.hw) for c in self.cams])
        return {
            "images": torch.from_numpy(images).permute(0, 3, 1, 2),  # (C, 3, H, W) uint8
            "state": torch.as_tensor(ep.state[t], dtype=torch.float32),
            "actions": torch.as_tensor(ep.action[rows], dtype=torch.float32),
            "is_pad": torch.as_tensor(np.arange(t, t + self.chunk) >= n),
        }
