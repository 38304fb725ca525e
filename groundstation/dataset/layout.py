"""LeRobotDataset v3.0 on disk: paths, the features schema, info.json.

Treated as a file format (pyarrow + PyAV), not through the lerobot package. This recorder
writes one data file and one video file per camera for each episode (``file_index`` = the
episode's place in its chunk): v3 allows several episodes per file, and one per file is what
makes an episode appear atomically and a crash lose at most the episode being recorded.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

ImageFormat = Literal["video", "jpeg"]
"""How camera frames are stored: "video" — one H.264 MP4 per camera per episode, encoded while
recording; "jpeg" — the camera's own JPEG bytes in the data parquet (LeRobot's ``image``
feature: struct of bytes and path), no decoding or re-encoding at all."""

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
STAGING = ".staging"
"""Episodes being recorded; never part of the dataset (removed on reopen)."""

INDEX_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


class DatasetError(RuntimeError):
    """The dataset on disk is missing, inconsistent, or not what the caller asked for."""


@dataclass(frozen=True)
class VectorFeature:
    key: str
    names: tuple[str, ...]
    dtype: str = "float32"
    categories: tuple[str, ...] = ()
    """A categorical column stores an index into these (written to info.json beside names)."""


@dataclass(frozen=True)
class VideoFeature:
    key: str
    height: int
    width: int


def episode_location(episode_index: int) -> dict[str, int]:
    return {
        "chunk_index": episode_index // CHUNKS_SIZE,
        "file_index": episode_index % CHUNKS_SIZE,
    }


def data_path(root: Path, episode_index: int) -> Path:
    return root / DATA_PATH.format(**episode_location(episode_index))


def video_path(root: Path, key: str, episode_index: int) -> Path:
    return root / VIDEO_PATH.format(video_key=key, **episode_location(episode_index))


def features_schema(
    vectors: tuple[VectorFeature, ...],
    videos: tuple[VideoFeature, ...],
    fps: int,
    codec: str,
    image_format: ImageFormat = "video",
) -> dict:
    features: dict[str, dict] = {}
    for v in vectors:
        features[v.key] = {"dtype": v.dtype, "shape": [len(v.names)], "names": list(v.names)}
        if v.categories:
            features[v.key]["categories"] = list(v.categories)
    for c in videos:
        if image_format == "jpeg":
            features[c.key] = {
                "dtype": "image",
                "shape": [c.height, c.width, 3],
                "names": ["height", "width", "channels"],
            }
            continue
        features[c.key] = {
            "dtype": "video",
            "shape": [c.height, c.width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": c.height,
                "video.width": c.width,
                "video.codec": codec,
                "video.pix_fmt": "yuv420p",
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        }
    return features | INDEX_FEATURES


def write_json_atomic(path: Path, obj: object) -> None:
    """Write-then-rename: a reader (or a crash) never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_info(root: Path) -> dict:
    path = root / INFO_PATH
    if not path.is_file():
        raise DatasetError(f"{root} is not a LeRobot dataset: {INFO_PATH} is missing")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from exc
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise DatasetError(
            f"{path}: codebase_version {info.get('codebase_version')!r}, "
            f"this reader handles {CODEBASE_VERSION!r}"
        )
    return info
