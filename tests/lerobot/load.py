"""Load a flyinghand dataset with LeRobot's own ``LeRobotDataset`` (run in the LeRobot venv,
offline) and write what it returned to an .npz for ``tests/test_lerobot_load.py``.

usage: load.py DATASET_DIR OUT.npz
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import stub_torchvision

stub_torchvision.install()
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def main(root: str, out: str) -> None:
    ds = LeRobotDataset(repo_id="local/flyinghand", root=root)
    fps = ds.fps
    shifted = LeRobotDataset(
        repo_id="local/flyinghand",
        root=root,
        delta_timestamps={"action": [0.0, 1 / fps, 2 / fps]},
    )
    cams = sorted(k for k in ds.meta.features if k.startswith("observation.images."))
    saved: dict[str, np.ndarray] = {}
    summary: dict = {"len": len(ds), "episodes": ds.num_episodes, "cameras": cams, "items": {}}
    for name, i in (("first", 0), ("last", len(ds) - 1), ("mid", len(ds) // 2)):
        item = ds[i]
        summary["items"][name] = {
            "index": int(item["index"]),
            "episode_index": int(item["episode_index"]),
            "frame_index": int(item["frame_index"]),
            "task": item["task"],
            "mpc.ok": float(item["mpc.ok"]),
        }
        saved[f"{name}_action"] = item["action"].numpy()
        saved[f"{name}_state"] = item["observation.state"].numpy()
        for cam in cams:
            saved[f"{name}_{cam}"] = item[cam].numpy()  # float CHW in [0, 1]
        window = shifted[i]
        saved[f"{name}_action_window"] = window["action"].numpy()
        saved[f"{name}_action_window_pad"] = window["action_is_pad"].numpy()
    np.savez(out, **saved)
    Path(out).with_suffix(".json").write_text(json.dumps(summary))


if __name__ == "__main__":
    main(*sys.argv[1:])
