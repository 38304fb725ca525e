"""``flyinghand dataset info`` / ``check``: what a dataset holds, and whether it is consistent.

The check reads every file: per episode, the data rows (count, contiguous frame and global
indices, timestamps = frame_index / fps within 1e-4 s, episode and task indices) and each
camera's video (it decodes, its frame count equals the data rows, its timestamps match).
Each inconsistency is one line naming the file and what is wrong; so is each point where
LeRobot's loader would read the dataset otherwise than it was meant (``conformance``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from flyinghand.groundstation.dataset.conformance import (
    column_problems,
    stats_problems,
    tasks_problems,
)
from flyinghand.groundstation.dataset.layout import (
    EPISODES_PATH,
    TASKS_PATH,
    DatasetError,
    data_path,
    read_info,
    video_path,
)
from flyinghand.groundstation.dataset.video import count_frames

TIMESTAMP_TOL_S = 1e-4


def _episodes(root: Path) -> list[dict]:
    path = root / EPISODES_PATH
    if not path.exists():
        return []
    try:
        return pq.read_table(path).to_pylist()
    except Exception as exc:
        raise DatasetError(f"{path}: unreadable episodes table ({exc})") from exc


def dataset_info(root: str | Path) -> dict:
    root = Path(root)
    info = read_info(root)
    episodes = _episodes(root)
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    videos = [k for k, f in info["features"].items() if f["dtype"] in ("video", "image")]
    tasks = pq.read_table(root / TASKS_PATH).column("task").to_pylist() if episodes else []
    return {
        "episodes": len(episodes),
        "frames": sum(e["length"] for e in episodes),
        "fps": info["fps"],
        "tasks": tasks,
        "cameras": videos,
        "seconds": sum(e["length"] for e in episodes) / info["fps"],
        "success": sum(1 for e in episodes if e.get("success")),
        "size_mb": size / 1e6,
    }


def camera_frames(root: str | Path) -> dict[str, tuple[int, int]]:
    """Per camera, over every episode: (data rows, frames the dataset holds for them) — video
    frames that decode, or rows holding a whole JPEG. A camera's missing frames are the
    difference (a file that does not decode holds none)."""
    root = Path(root)
    info = read_info(root)
    kinds = {k: f["dtype"] for k, f in info["features"].items() if f["dtype"] in ("video", "image")}
    out = dict.fromkeys(kinds, (0, 0))
    for ep in _episodes(root):
        idx, n = ep["episode_index"], ep["length"]
        for key, kind in kinds.items():
            rows, held = out[key]
            out[key] = (rows + n, held + _frames_held(root, key, kind, idx))
    return out


def _frames_held(root: Path, key: str, kind: str, idx: int) -> int:
    try:
        if kind == "video":
            return count_frames(video_path(root, key, idx))[0]
        blobs = pq.read_table(data_path(root, idx), columns=[key]).column(key).to_pylist()
    except Exception:  # missing or unreadable: check_dataset names the file and the error
        return 0
    return sum(1 for v in blobs if v and _whole_jpeg(v["bytes"]))


def _whole_jpeg(b: bytes | None) -> bool:
    return bool(b) and b[:2] == b"\xff\xd8" and b[-2:] == b"\xff\xd9"


def check_dataset(root: str | Path) -> list[str]:
    """Every inconsistency found, one line each (empty: the dataset is sound)."""
    root = Path(root)
    info = read_info(root)
    fps = info["fps"]
    problems: list[str] = []
    episodes = _episodes(root)
    videos = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    if info["total_episodes"] != len(episodes):
        problems.append(
            f"meta/info.json: total_episodes {info['total_episodes']}, "
            f"episodes table has {len(episodes)}"
        )
    expected_start = 0
    for i, ep in enumerate(episodes):
        idx, n = ep["episode_index"], ep["length"]
        if idx != i:
            problems.append(f"{EPISODES_PATH}: row {i} has episode_index {idx} (a gap)")
        span = (ep["dataset_from_index"], ep["dataset_to_index"])
        if span != (expected_start, expected_start + n):
            problems.append(
                f"{EPISODES_PATH}: episode {idx} spans [{ep['dataset_from_index']}, "
                f"{ep['dataset_to_index']}), expected [{expected_start}, {expected_start + n})"
            )
        expected_start += n
        problems += _check_data(root, idx, n, ep["dataset_from_index"], fps, info["features"])
        for key in videos:
            problems += _check_video(root, key, idx, n, fps)
    if episodes:
        problems += tasks_problems(root) + stats_problems(root, info["features"])
    if info["total_frames"] != expected_start:
        problems.append(
            f"meta/info.json: total_frames {info['total_frames']}, episodes sum to {expected_start}"
        )
    return problems


def _check_data(root: Path, idx: int, n: int, start: int, fps: int, features: dict) -> list[str]:
    images = {k: f["shape"] for k, f in features.items() if f["dtype"] == "image"}
    path = data_path(root, idx)
    name = path.relative_to(root)
    if not path.exists():
        return [f"{name}: missing (episode {idx})"]
    try:
        t = pq.read_table(path)
    except Exception as exc:
        return [f"{name}: unreadable parquet ({exc})"]
    out = []
    if t.num_rows != n:
        out.append(f"{name}: {t.num_rows} rows, episode {idx} has length {n}")
        return out
    fi = t.column("frame_index").to_numpy()
    if not np.array_equal(fi, np.arange(n)):
        gaps = np.flatnonzero(np.diff(fi) != 1)
        out.append(f"{name}: frame_index not 0..{n - 1} (first gap after row {gaps[:1]})")
    ts = t.column("timestamp").to_numpy().astype(np.float64)
    err = np.abs(ts - fi / fps)
    if err.max(initial=0.0) > TIMESTAMP_TOL_S:
        row = int(err.argmax())
        out.append(
            f"{name}: timestamp {ts[row]:.6f} s at frame {fi[row]} is not frame_index/fps "
            f"({fi[row] / fps:.6f} s)"
        )
    if not np.array_equal(t.column("episode_index").to_numpy(), np.full(n, idx)):
        out.append(f"{name}: episode_index is not {idx} on every row")
    if not np.array_equal(t.column("index").to_numpy(), start + np.arange(n)):
        out.append(f"{name}: index is not {start}..{start + n - 1}")
    for key, shape in images.items():
        out += _check_images(t, name, key, shape)
    out += column_problems(name, t, features)
    return out


def _check_images(t, name: Path, key: str, shape: list[int]) -> list[str]:
    """Every row holds a whole JPEG (start and end markers); the first decodes to ``shape``."""
    import cv2

    if key not in t.column_names:
        return [f"{name}: no {key} column"]
    blobs = [None if v is None else v["bytes"] for v in t.column(key).to_pylist()]
    bad = [i for i, b in enumerate(blobs) if not _whole_jpeg(b)]
    if bad:
        return [f"{name}: {key} row {bad[0]} is not a whole JPEG ({len(bad)} such rows)"]
    first = cv2.imdecode(np.frombuffer(blobs[0], np.uint8), cv2.IMREAD_COLOR)
    if first is None or list(first.shape) != list(shape):
        got = None if first is None else list(first.shape)
        return [f"{name}: {key} row 0 decodes to {got}, the features say {shape}"]
    return []


def _check_video(root: Path, key: str, idx: int, n: int, fps: int) -> list[str]:
    path = video_path(root, key, idx)
    name = path.relative_to(root)
    if not path.exists():
        return [f"{name}: missing (episode {idx}, camera {key})"]
    try:
        frames, times = count_frames(path)
    except Exception as exc:
        return [f"{name}: does not decode ({exc})"]
    if frames != n:
        return [f"{name}: {frames} video frames, {n} data rows"]
    err = np.abs(np.asarray(times) - np.arange(n) / fps)
    if err.max(initial=0.0) > TIMESTAMP_TOL_S:
        return [f"{name}: frame {int(err.argmax())} timestamp off by {err.max():.6f} s"]
    return []
