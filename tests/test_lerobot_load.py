"""Datasets LeRobot itself loads: both image modes written by our writer (the recorder's
features, shape-[1] columns included, two tasks), read by ``LeRobotDataset(repo_id, root)``
of LeRobot 0.4.4 in its own venv (``.ci/lerobot-venv``), offline. Checked: ``ds[0]`` and
``ds[-1]`` against our rows, ``item["task"]`` is the task string, ``delta_timestamps`` on
the action (with padding at the episode end), and each camera frame equals our decode.

Stubbed there, and why: torchvision (``tests/lerobot/stub_torchvision.py``: PyPI's build for
torch 2.13 is CUDA-only and does not import beside the CPU torch): its ToTensor and a PyAV
VideoReader; LeRobot's own decode loop and timestamp check run as they are. torchcodec is not
installed (its wheel needs CUDA libraries and a system FFmpeg), so LeRobot picks "pyav".
"""

import json
import os
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import recorded_rows, rerecord
from flyinghand.groundstation.dataset.check import check_dataset
from flyinghand.groundstation.dataset.layout import data_path, video_path
from flyinghand.groundstation.dataset.video import read_frames

ROOT = Path(__file__).resolve().parents[1]
VENV_PYTHON = ROOT / "build" / "lerobot-venv" / "bin" / "python"
TASKS = ("insert the peg", "rotate the valve", "insert the peg")
ROWS = 30


@pytest.fixture(scope="module")
def recorded(demo_dataset):
    return recorded_rows(demo_dataset)


def _write(root: Path, recorded, image_format: str) -> Path:
    spans = [(task, range(e * ROWS, (e + 1) * ROWS)) for e, task in enumerate(TASKS)]
    rerecord(root, recorded, spans, image_format)
    assert check_dataset(root) == []
    return root


def _load_with_lerobot(root: Path, tmp: Path) -> tuple[dict, dict]:
    if not VENV_PYTHON.exists():
        pytest.skip(f"no LeRobot venv at {VENV_PYTHON}: run bash .ci/lerobot-venv")
    out = tmp / f"{root.name}.npz"
    env = os.environ | {"HF_HUB_OFFLINE": "1", "HF_HOME": str(tmp / "hf")}
    proc = subprocess.run(
        [str(VENV_PYTHON), str(ROOT / "tests" / "lerobot" / "load.py"), str(root), str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.with_suffix(".json").read_text()), dict(np.load(out))


def _ours(root: Path, image_format: str, key: str, episode: int, frame: int) -> np.ndarray:
    """Our decode of a camera frame, as float CHW in [0, 1] like LeRobot's item."""
    if image_format == "video":
        rgb = read_frames(video_path(root, key, episode))[frame]
    else:
        table = pq.read_table(data_path(root, episode), columns=[key])
        jpeg = table.column(key).to_pylist()[frame]["bytes"]
        rgb = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    return rgb.transpose(2, 0, 1).astype(np.float32) / 255.0


@pytest.mark.parametrize("image_format", ["jpeg", "video"])
def test_lerobot_loads_our_dataset(recorded, tmp_path, image_format):
    values, _ = recorded
    root = _write(tmp_path / image_format, recorded, image_format)
    summary, arrays = _load_with_lerobot(root, tmp_path)
    n = ROWS * len(TASKS)
    assert summary["len"] == n and summary["episodes"] == len(TASKS)
    cams = summary["cameras"]
    assert cams == ["observation.images.base", "observation.images.ee"]
    for name, index in (("first", 0), ("last", n - 1), ("mid", n // 2)):
        item = summary["items"][name]
        episode, frame = divmod(index, ROWS)
        assert (item["index"], item["episode_index"], item["frame_index"]) == (
            index,
            episode,
            frame,
        )
        assert item["task"] == TASKS[episode]  # the string, not a row number
        assert item["mpc.ok"] == values["mpc.ok"][index]  # a shape-[1] column, as a scalar
        assert np.allclose(arrays[f"{name}_action"], values["action"][index])
        assert np.allclose(arrays[f"{name}_state"], values["observation.state"][index])
        # delta_timestamps: rows t, t+1, t+2 of the same episode, padded past its end.
        window, pad = arrays[f"{name}_action_window"], arrays[f"{name}_action_window_pad"]
        last = (episode + 1) * ROWS - 1
        want = [values["action"][min(index + k, last)] for k in range(3)]
        assert window.shape == (3, 8) and np.allclose(window, want)
        assert list(pad) == [index + k > last for k in range(3)]
        for cam in cams:
            theirs, ours = arrays[f"{name}_{cam}"], _ours(root, image_format, cam, episode, frame)
            assert theirs.shape == ours.shape == (3, 480, 640)
            # One decoder (FFmpeg) for video; PIL vs OpenCV's libjpeg for JPEG.
            assert np.abs(theirs - ours).max() <= (1e-6 if image_format == "video" else 3 / 255)
