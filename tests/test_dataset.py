"""LeRobotDataset v3.0 recording: round trip, discard/re-record, crash safety, the checker."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from flyinghand.groundstation.dataset.check import camera_frames, check_dataset, dataset_info
from flyinghand.groundstation.dataset.layout import (
    DatasetError,
    VectorFeature,
    VideoFeature,
    data_path,
    video_path,
)
from flyinghand.groundstation.dataset.stats import merge_stats, vector_stats
from flyinghand.groundstation.dataset.video import (
    KEYFRAME_INTERVAL,
    keyframe_count,
    read_frame,
    read_frames,
)
from flyinghand.groundstation.dataset.writer import DatasetWriter

VECS = (
    VectorFeature("action", ("x", "y", "z", "qw", "qx", "qy", "qz", "gripper")),
    VectorFeature("observation.state", ("x", "y", "z", "qw", "qx", "qy", "qz")),
    VectorFeature("mpc.ok", ("ok",)),
)
CAMS = (
    VideoFeature("observation.images.base", 48, 64),
    VideoFeature("observation.images.ee", 48, 64),
)


def frame_values(ep: int, i: int) -> dict[str, np.ndarray]:
    return {
        "action": np.arange(8, dtype=np.float32) + 100 * ep + 0.01 * i,
        "observation.state": np.full(7, ep - 0.5 * i, np.float32),
        "mpc.ok": [float(i % 3 != 0)],
    }


def image(ep: int, i: int) -> np.ndarray:
    """A flat colour that encodes (episode, frame): survives lossy video coding."""
    return np.full((48, 64, 3), (40 * ep % 250, (5 * i) % 250, 128), np.uint8)


def record(root, ep: int, n: int, task="peg_in_hole", success=True, writer=None):
    w = writer or DatasetWriter(root, fps=50, vectors=VECS, videos=CAMS)
    rec = w.start_episode(task)
    for i in range(n):
        rec.add_frame(frame_values(ep, i), {c.key: image(ep, i) for c in CAMS})
    return w, rec.keep(success=success)


def test_round_trip(tmp_path):
    w, first = record(tmp_path, 0, 30)
    _, second = record(tmp_path, 1, 20, task="rotate_valve", writer=w)
    assert (first, second) == (0, 1)
    assert check_dataset(tmp_path) == []
    assert not (tmp_path / ".staging").exists()  # a clean run leaves no staging behind
    info = dataset_info(tmp_path)
    assert (info["episodes"], info["frames"], info["tasks"]) == (
        2, 50, ["peg_in_hole", "rotate_valve"],
    )  # fmt: skip
    t = pq.read_table(data_path(tmp_path, 1))
    actions = np.stack(t.column("action").to_numpy(zero_copy_only=False))
    assert np.allclose(actions, [frame_values(1, i)["action"] for i in range(20)])
    assert t.column("index").to_pylist() == list(range(30, 50))
    assert set(t.column("task_index").to_pylist()) == {1}
    for cam in CAMS:
        frames = read_frames(video_path(tmp_path, cam.key, 1))
        assert len(frames) == 20
        for i, f in enumerate(frames):
            assert np.abs(f.mean(axis=(0, 1)) - image(1, i)[0, 0]).max() < 6, (cam.key, i)


def test_discard_and_rerecord_leave_no_trace(tmp_path):
    w, _ = record(tmp_path, 0, 10)
    bad = w.start_episode("peg_in_hole")
    for i in range(25):
        bad.add_frame(frame_values(7, i), {c.key: image(7, i) for c in CAMS})
    bad.discard()
    _, index = record(tmp_path, 1, 15, writer=w)
    assert index == 1  # the discarded take did not use up an episode index
    assert check_dataset(tmp_path) == []
    assert dataset_info(tmp_path)["frames"] == 25
    assert not (tmp_path / ".staging").exists()
    t = pq.read_table(data_path(tmp_path, 1))
    assert np.allclose(
        t.column("observation.state").to_pylist()[0], frame_values(1, 0)["observation.state"]
    )
    for cam in CAMS:
        frames = read_frames(video_path(tmp_path, cam.key, 1))
        assert len(frames) == 15
        assert all(abs(float(f[..., 0].mean()) - image(1, 0)[0, 0, 0]) < 6 for f in frames)


def test_sigkill_mid_episode_keeps_earlier_episodes_and_reopens(tmp_path):
    root = tmp_path / "ds"
    proc = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("dataset_recorder_proc.py")), str(root)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).parent)},
    )
    try:
        assert proc.stdout.readline().strip() == "recording"
        time.sleep(0.5)  # mid-episode: frames staged, encoders running
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert (root / ".staging").exists()  # the killed episode's leftovers
    assert dataset_info(root)["episodes"] == 2
    assert check_dataset(root) == []
    _, index = record(root, 2, 12)  # reopens, cleans up, appends
    assert index == 2
    assert check_dataset(root) == []
    assert dataset_info(root)["frames"] == 40 + 40 + 12
    assert not (root / ".staging").exists()


def test_reopen_refuses_other_features(tmp_path):
    record(tmp_path, 0, 5)
    with pytest.raises(DatasetError, match="other features or fps"):
        DatasetWriter(tmp_path, fps=30, vectors=VECS, videos=CAMS)


def test_check_names_each_inconsistency(tmp_path):
    record(tmp_path, 0, 20)
    record(tmp_path, 1, 20, writer=DatasetWriter(tmp_path, fps=50, vectors=VECS, videos=CAMS))
    assert camera_frames(tmp_path) == {c.key: (40, 40) for c in CAMS}  # every frame decodes
    # A video cut short, and a data file with a row missing.
    v = video_path(tmp_path, CAMS[1].key, 0)
    v.write_bytes(v.read_bytes()[: len(v.read_bytes()) // 3])
    d = data_path(tmp_path, 1)
    pq.write_table(pq.read_table(d).slice(0, 19), d)
    problems = check_dataset(tmp_path)
    assert any(
        p.startswith("videos/observation.images.ee/chunk-000/file-000.mp4") for p in problems
    )
    assert any("file-001.parquet: 19 rows, episode 1 has length 20" in p for p in problems)
    rows, held = camera_frames(tmp_path)[CAMS[1].key]
    assert rows == 40 and held < 40  # the cut video's frames are missing, counted
    os.remove(video_path(tmp_path, CAMS[0].key, 1))
    assert camera_frames(tmp_path)[CAMS[0].key] == (40, 20)  # a missing file holds none
    assert any(
        "missing (episode 1, camera observation.images.base)" in p for p in check_dataset(tmp_path)
    )
    with pytest.raises(DatasetError, match="meta/info.json is missing"):
        check_dataset(tmp_path / "nowhere")


def test_merged_stats_equal_stats_of_the_concatenation():
    rng = np.random.default_rng(0)
    parts = [rng.normal(i, 1 + i, size=(10 + 7 * i, 3)) for i in range(4)]
    merged = merge_stats([vector_stats(p) for p in parts])
    whole = vector_stats(np.concatenate(parts))
    for k in ("min", "max", "mean", "std", "count"):
        assert np.allclose(merged[k], whole[k]), k


def test_dataset_cli(tmp_path):
    record(tmp_path, 0, 10)
    cli = [sys.executable, "-m", "flyinghand.groundstation.cli", "dataset"]
    r = subprocess.run([*cli, "check", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0 and "ok: 1 episodes, 10 frames" in r.stdout
    r = subprocess.run([*cli, "info", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0 and "peg_in_hole" in r.stdout
    os.remove(data_path(tmp_path, 0))
    r = subprocess.run([*cli, "check", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 1 and "file-000.parquet: missing (episode 0)" in r.stdout
    r = subprocess.run([*cli, "check", str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 2 and "is not a LeRobot dataset" in r.stderr


def _jpeg(ep: int, i: int) -> bytes:
    import cv2

    return cv2.imencode(".jpg", image(ep, i))[1].tobytes()


def test_jpeg_images_round_trip_byte_for_byte_and_the_check_reads_them(tmp_path):
    w = DatasetWriter(tmp_path, fps=50, vectors=VECS, videos=CAMS, image_format="jpeg")
    rec = w.start_episode("pick_and_place")
    sent = [{c.key: _jpeg(0, i) for c in CAMS} for i in range(25)]
    for i in range(25):
        rec.add_frame(frame_values(0, i), sent[i])
    assert rec.keep() == 0
    assert check_dataset(tmp_path) == []
    assert not (tmp_path / "videos").exists()
    info = dataset_info(tmp_path)
    assert info["cameras"] == [c.key for c in CAMS] and info["frames"] == 25
    t = pq.read_table(data_path(tmp_path, 0))
    for cam in CAMS:
        got = [v["bytes"] for v in t.column(cam.key).to_pylist()]
        assert got == [s[cam.key] for s in sent]
    # A dataset of the other image format is not appended to.
    with pytest.raises(DatasetError, match="other features"):
        DatasetWriter(tmp_path, fps=50, vectors=VECS, videos=CAMS)
    # Bytes that are not a JPEG are refused at the door.
    w2 = DatasetWriter(tmp_path / "b", fps=50, vectors=VECS, videos=CAMS, image_format="jpeg")
    bad = w2.start_episode("x")
    with pytest.raises(DatasetError, match="observation.images.ee: 3 bytes that are not a JPEG"):
        bad.add_frame(frame_values(0, 0), {CAMS[0].key: _jpeg(0, 0), CAMS[1].key: b"abc"})


def test_check_catches_a_truncated_jpeg(tmp_path):
    import pyarrow as pa
    from flyinghand.groundstation.dataset.writer import IMAGE_TYPE

    w = DatasetWriter(tmp_path, fps=50, vectors=VECS, videos=CAMS, image_format="jpeg")
    rec = w.start_episode("pick_and_place")
    for i in range(10):
        rec.add_frame(frame_values(0, i), {c.key: _jpeg(0, i) for c in CAMS})
    rec.keep()
    path = data_path(tmp_path, 0)
    t = pq.read_table(path)
    blobs = t.column(CAMS[1].key).to_pylist()
    blobs[4] = {"bytes": blobs[4]["bytes"][:-100], "path": None}
    col = t.schema.get_field_index(CAMS[1].key)
    pq.write_table(t.set_column(col, CAMS[1].key, pa.array(blobs, IMAGE_TYPE)), path)
    (problem,) = check_dataset(tmp_path)
    assert "observation.images.ee row 4 is not a whole JPEG (1 such rows)" in problem
    assert camera_frames(tmp_path) == {CAMS[0].key: (10, 10), CAMS[1].key: (10, 9)}


def test_a_random_frame_decodes_from_its_keyframe_not_the_episode_start(tmp_path):
    _, index = record(tmp_path, 3, 95)
    path = video_path(tmp_path, CAMS[0].key, index)
    assert keyframe_count(path) >= -(-95 // KEYFRAME_INTERVAL)
    every = read_frames(path)
    for i in (0, 9, 10, 47, 63, 94):
        frame, packets = read_frame(path, i)
        assert packets <= KEYFRAME_INTERVAL, (i, packets)
        assert np.array_equal(frame, every[i])
    assert read_frame(path, 94)[1] == 94 % KEYFRAME_INTERVAL + 1
    with pytest.raises(ValueError, match="has no frame 95"):
        read_frame(path, 95)


def test_bench_seek_measures_each_interval_and_names_a_bad_flag(tmp_path, capsys):
    import cv2
    from flyinghand.groundstation.cli import main
    from flyinghand.groundstation.dataset.seekbench import measure

    jpegs = [cv2.imencode(".jpg", image(0, i))[1].tobytes() for i in range(60)]
    figures = measure({"base": jpegs, "ee": jpegs}, 50.0, (2, 25), 20, 0, tmp_path)
    assert figures["g2_packets_per_frame_max"] <= 2 < figures["g25_packets_per_frame_max"] <= 25
    assert figures["g2_keyframes"] == 2 * 30 and figures["g25_keyframes"] >= 2 * 3
    assert figures["g2_MB_per_min"] > 0 and figures["g25_MB_per_min"] > 0
    assert figures["g2_sample_ms_p50"] > 0 and figures["jpeg_sample_ms_p50"] > 0
    assert main(["bench", "seek", "--intervals", "10,x"]) == 2
    assert "--intervals: comma-separated integers, got '10,x'" in capsys.readouterr().err


def test_check_names_what_lerobot_would_read_otherwise(tmp_path):
    """Each point of the LeRobot format the loader depends on, broken one by one in a good
    dataset (the layout of datasets written before they were fixed)."""
    import json

    import pyarrow as pa
    from flyinghand.groundstation.dataset.layout import STATS_PATH, TASKS_PATH
    from flyinghand.groundstation.dataset.stats import STAT_NAMES

    record(tmp_path, 0, 30)
    assert check_dataset(tmp_path) == []
    stats = json.loads((tmp_path / STATS_PATH).read_text())
    assert set(stats) == {v.key for v in VECS} | {c.key for c in CAMS} | {
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    }
    assert all(set(entry) == set(STAT_NAMES) for entry in stats.values())
    assert np.shape(stats[CAMS[0].key]["mean"]) == (3, 1, 1)
    assert pq.read_table(data_path(tmp_path, 0)).schema.field("mpc.ok").type == pa.float32()

    pq.write_table(pa.table({"task": ["peg_in_hole"], "task_index": [0]}), tmp_path / TASKS_PATH)
    t = pq.read_table(data_path(tmp_path, 0))
    ok = t.column("mpc.ok").combine_chunks()
    listed = pa.FixedSizeListArray.from_arrays(ok, 1)
    pq.write_table(
        t.set_column(t.schema.get_field_index("mpc.ok"), "mpc.ok", listed), data_path(tmp_path, 0)
    )
    del stats[CAMS[0].key], stats["timestamp"], stats["action"]["q01"]
    (tmp_path / STATS_PATH).write_text(json.dumps(stats))
    problems = check_dataset(tmp_path)
    assert problems == [
        "data/chunk-000/file-000.parquet: mpc.ok is stored as fixed_size_list<element: float>[1] "
        "for shape [1]; LeRobot's features give a plain scalar",
        f"{TASKS_PATH}: the task strings are not the table's index (index a range): LeRobot "
        "looks tasks up in the index, and item['task'] would be a row number",
        f"{STATS_PATH}: no entry for {CAMS[0].key}, timestamp",
        f"{STATS_PATH}: action lacks q01",
    ], problems
