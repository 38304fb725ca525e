"""Record episodes into a LeRobotDataset v3.0 directory, one complete episode at a time.

An episode is staged under ``.staging/`` while it records (data rows in memory, each camera
streaming into its own video file), and becomes part of the dataset only in ``keep()``: its
files are renamed into place, then the episodes table — the dataset's source of truth — is
rewritten atomically, then info.json and stats.json. A crash at any point loses at most the
episode being recorded: on reopen, staging and any files no episode row refers to are removed,
and info.json is rebuilt from the episodes table.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from flyinghand.groundstation.dataset.layout import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    EPISODES_PATH,
    INDEX_FEATURES,
    INFO_PATH,
    STAGING,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_PATH,
    DatasetError,
    ImageFormat,
    VectorFeature,
    VideoFeature,
    data_path,
    episode_location,
    features_schema,
    read_info,
    video_path,
    write_json_atomic,
)
from flyinghand.groundstation.dataset.stats import (
    IMAGE_SAMPLE_EVERY,
    STAT_NAMES,
    ImageStats,
    merge_stats,
    vector_stats,
)
from flyinghand.groundstation.dataset.video import VideoEncoder

IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])


def _jpeg(key: str, image: bytes | np.ndarray) -> bytes:
    if isinstance(image, np.ndarray):
        import cv2

        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        if not ok:
            raise DatasetError(f"{key}: could not JPEG-encode a {image.shape} image")
        return buf.tobytes()
    if not image.startswith(b"\xff\xd8"):
        raise DatasetError(f"{key}: {len(image)} bytes that are not a JPEG (no SOI marker)")
    return bytes(image)


def _write_parquet_atomic(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".parquet.tmp")
    pq.write_table(table, tmp)
    tmp.replace(path)


def tasks_table(tasks: list[str]) -> pa.Table:
    """``meta/tasks.parquet``: a ``task_index`` column indexed by the task string, with the
    pandas metadata that makes pandas (LeRobot's reader) restore that index: LeRobot looks a
    task up in the index and returns the index entry as ``item["task"]``."""
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": tasks})
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": "task",
                "field_name": "task",
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _vector_column(values: np.ndarray) -> pa.Array:
    """(N, D) float32 -> a parquet column as LeRobot's features give it: a plain float for
    shape [1], a fixed-size list otherwise."""
    if values.shape[1] == 1:
        return pa.array(values[:, 0], pa.float32())
    return pa.FixedSizeListArray.from_arrays(
        pa.array(values.reshape(-1), pa.float32()), values.shape[1]
    )


def _unstage(staging: Path) -> None:
    """Remove an episode's staging folder, and ``.staging/`` with it once empty: a clean run
    leaves nothing of it in the dataset."""
    shutil.rmtree(staging, ignore_errors=True)
    with contextlib.suppress(OSError):  # another episode's staging is still there
        staging.parent.rmdir()


@dataclass
class Event:
    t: float
    """Seconds since the episode started."""
    kind: str
    detail: str = ""


@dataclass
class EpisodeRecorder:
    """One episode being recorded; get it from ``DatasetWriter.start_episode``."""

    writer: DatasetWriter
    episode_index: int
    task: str
    staging: Path
    encoders: dict[str, VideoEncoder]
    columns: dict[str, list[np.ndarray]]
    images: dict[str, list[bytes]] = field(default_factory=dict)
    """Per camera, the JPEG of each row (image_format "jpeg"; empty for video)."""
    events: list[Event] = field(default_factory=list)
    started: float = field(default_factory=time.monotonic)
    done: bool = False

    @property
    def frames(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    def add_frame(self, values: dict[str, np.ndarray], images: dict[str, bytes]) -> None:
        """One row: every vector feature and one image (JPEG bytes or RGB) per camera."""
        if self.done:
            raise DatasetError(f"episode {self.episode_index} is already closed")
        missing = [k for k in self.columns if k not in values]
        missing += [c.key for c in self.writer.videos if c.key not in images]
        if missing:
            raise DatasetError(f"frame {self.frames} is missing {', '.join(missing)}")
        for key, col in self.columns.items():
            v = np.asarray(values[key], np.float32).reshape(-1)
            if v.shape != (self.writer.vector_size[key],):
                raise DatasetError(
                    f"{key}: shape {v.shape}, expected ({self.writer.vector_size[key]},)"
                )
            col.append(v)
        for key, enc in self.encoders.items():
            enc.add(images[key])
        for key, col in self.images.items():
            col.append(_jpeg(key, images[key]))

    def add_event(self, kind: str, detail: str = "") -> None:
        self.events.append(Event(time.monotonic() - self.started, kind, detail))

    def keep(self, success: bool | None = None) -> int:
        """Finish the episode and make it part of the dataset; returns its index."""
        if self.done:
            raise DatasetError(f"episode {self.episode_index} is already closed")
        self.done = True
        try:
            if self.frames == 0:
                raise DatasetError(f"episode {self.episode_index} has no frames")
            frames = {key: enc.close() for key, enc in self.encoders.items()}
            for key, n in frames.items():
                if n != self.frames:
                    raise DatasetError(
                        f"{key}: {n} video frames for {self.frames} data rows "
                        f"({self.encoders[key].dropped} dropped: the encoder was stuck)"
                    )
            return self.writer._commit(self, success)
        except BaseException:
            _unstage(self.staging)
            raise

    def discard(self) -> None:
        """Throw the take away: nothing of it stays in data, videos or meta."""
        if self.done:
            return
        self.done = True
        for enc in self.encoders.values():
            with contextlib.suppress(Exception):  # a broken take is being thrown away anyway
                enc.abort()
        _unstage(self.staging)
        self.writer._active = None


class DatasetWriter:
    def __init__(
        self,
        root: str | Path,
        *,
        fps: int,
        vectors: tuple[VectorFeature, ...],
        videos: tuple[VideoFeature, ...],
        robot_type: str = "flyinghand_uam",
        codec: str = "h264",
        image_format: ImageFormat = "video",
    ) -> None:
        self.root = Path(root)
        self.fps, self.codec, self.image_format = fps, codec, image_format
        self.vectors, self.videos = vectors, videos
        self.vector_size = {v.key: len(v.names) for v in vectors}
        self.features = features_schema(vectors, videos, fps, codec, image_format)
        self.robot_type = robot_type
        self._active: EpisodeRecorder | None = None
        if (self.root / INFO_PATH).exists():
            self._reopen()
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            self.episodes: list[dict] = []
            self.tasks: list[str] = []
            self._write_meta()

    # --- opening ---------------------------------------------------------------------------
    def _reopen(self) -> None:
        info = read_info(self.root)
        if info.get("fps") != self.fps or info.get("features") != self.features:
            raise DatasetError(
                f"{self.root} holds a dataset with other features or fps "
                f"(fps {info.get('fps')}); record into a new directory"
            )
        ep_path = self.root / EPISODES_PATH
        self.episodes = pq.read_table(ep_path).to_pylist() if ep_path.exists() else []
        tasks_path = self.root / TASKS_PATH
        self.tasks = (
            pq.read_table(tasks_path).column("task").to_pylist() if tasks_path.exists() else []
        )
        # What a crash can leave: a staged episode, files no episode row refers to, an
        # info.json one episode behind the table. None of it is part of the dataset.
        shutil.rmtree(self.root / STAGING, ignore_errors=True)
        n = len(self.episodes)
        for path in list((self.root / "data").rglob("*.parquet")) + list(
            (self.root / "videos").rglob("*.mp4")
        ):
            chunk, file = int(path.parent.name.split("-")[1]), int(path.stem.split("-")[1])
            if chunk * CHUNKS_SIZE + file >= n:
                path.unlink()
        for tmp in self.root.rglob("*.tmp"):
            tmp.unlink()
        self._write_meta()

    # --- recording -------------------------------------------------------------------------
    @property
    def total_episodes(self) -> int:
        return len(self.episodes)

    @property
    def total_frames(self) -> int:
        return sum(e["length"] for e in self.episodes)

    def start_episode(self, task: str) -> EpisodeRecorder:
        if self._active is not None and not self._active.done:
            raise DatasetError(
                f"episode {self._active.episode_index} is still recording: keep or discard it"
            )
        index = len(self.episodes)
        staging = self.root / STAGING / f"episode-{index:06d}"
        shutil.rmtree(staging, ignore_errors=True)
        video = self.image_format == "video"
        encoders = {
            c.key: VideoEncoder(staging / f"{c.key}.mp4", c.width, c.height, self.fps, self.codec)
            for c in self.videos
            if video
        }
        self._active = EpisodeRecorder(
            self,
            index,
            task,
            staging,
            encoders,
            {v.key: [] for v in self.vectors},
            images={} if video else {c.key: [] for c in self.videos},
        )
        return self._active

    def _commit(self, ep: EpisodeRecorder, success: bool | None) -> int:
        index, n = ep.episode_index, ep.frames
        if ep.task not in self.tasks:
            self.tasks.append(ep.task)
        task_index = self.tasks.index(ep.task)
        start = self.total_frames
        frame_index = np.arange(n, dtype=np.int64)
        data = {key: _vector_column(np.stack(col)) for key, col in ep.columns.items()}
        for key, jpegs in ep.images.items():
            data[key] = pa.array([{"bytes": b, "path": None} for b in jpegs], IMAGE_TYPE)
        data |= {
            "timestamp": pa.array((frame_index / self.fps).astype(np.float32)),
            "frame_index": pa.array(frame_index),
            "episode_index": pa.array(np.full(n, index, np.int64)),
            "index": pa.array(start + frame_index),
            "task_index": pa.array(np.full(n, task_index, np.int64)),
        }
        staged = ep.staging / "data.parquet"
        staged.parent.mkdir(parents=True, exist_ok=True)  # (video encoders made it already)
        pq.write_table(pa.table(data), staged)
        loc = episode_location(index)
        row: dict = {
            "episode_index": index,
            "tasks": [ep.task],
            "length": n,
            "data/chunk_index": loc["chunk_index"],
            "data/file_index": loc["file_index"],
            "dataset_from_index": start,
            "dataset_to_index": start + n,
            "success": success,
            "events": json.dumps([e.__dict__ for e in ep.events]),
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
        }
        for c in self.videos if self.image_format == "video" else ():
            row[f"videos/{c.key}/chunk_index"] = loc["chunk_index"]
            row[f"videos/{c.key}/file_index"] = loc["file_index"]
            row[f"videos/{c.key}/from_timestamp"] = 0.0
            row[f"videos/{c.key}/to_timestamp"] = n / self.fps
        for key, stats in self._episode_stats(ep, data).items():
            for stat, value in stats.items():
                row[f"stats/{key}/{stat}"] = value
        # Files first, the episodes table last: until the table names the episode, its files
        # are orphans that a reopen removes.
        target = data_path(self.root, index)
        target.parent.mkdir(parents=True, exist_ok=True)
        staged.replace(target)
        for c in self.videos if self.image_format == "video" else ():
            dst = video_path(self.root, c.key, index)
            dst.parent.mkdir(parents=True, exist_ok=True)
            (ep.staging / f"{c.key}.mp4").replace(dst)
        _unstage(ep.staging)
        self.episodes.append(row)
        self._write_meta()
        self._active = None
        return index

    def _episode_stats(self, ep: EpisodeRecorder, data: dict[str, pa.Array]) -> dict[str, dict]:
        """Every feature's stats for this episode (``dataset.stats``)."""
        out = {key: vector_stats(np.stack(col)) for key, col in ep.columns.items()}
        for key in INDEX_FEATURES:
            out[key] = vector_stats(data[key].to_numpy())
        for key, enc in ep.encoders.items():
            out[key] = enc.image_stats.stats()
        for key, jpegs in ep.images.items():
            sampled = ImageStats()
            for jpeg in jpegs[::IMAGE_SAMPLE_EVERY]:
                bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_REDUCED_COLOR_4)
                sampled.add(bgr[:, :, ::-1], stride=1)  # decoded at a quarter: IMAGE_STRIDE
            out[key] = sampled.stats()
        return out

    # --- meta ------------------------------------------------------------------------------
    def _write_meta(self) -> None:
        if self.episodes:
            _write_parquet_atomic(pa.Table.from_pylist(self.episodes), self.root / EPISODES_PATH)
        if self.tasks:
            _write_parquet_atomic(tasks_table(self.tasks), self.root / TASKS_PATH)
        n = len(self.episodes)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": n,
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": f"0:{n}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.image_format == "video" and self.videos else None,
            "features": self.features,
        }
        write_json_atomic(self.root / INFO_PATH, info)
        stats = {
            key: merge_stats(
                [
                    {s: e[f"stats/{key}/{s}"] for s in STAT_NAMES if f"stats/{key}/{s}" in e}
                    for e in self.episodes
                ]
            )
            for key in self.features
            if self.episodes and all(f"stats/{key}/mean" in e for e in self.episodes)
        }
        write_json_atomic(self.root / STATS_PATH, stats)
