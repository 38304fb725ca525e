"""Playback of a recorded episode beside the live vehicle, in the 3D view.

The Playback folder lists the dataset's episodes; Play draws the episode's achieved EE path
(``observation.state``, magenta) and its commanded targets (``action``, pale) and moves a ghost
EE frame along the path at the recorded speed, while the live vehicle goes on being drawn as
usual. Reading is from the files on disk: a dataset being recorded into is safe to browse (only
complete episodes are listed).
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import viser
from flyinghand.groundstation.dataset.layout import EPISODES_PATH, DatasetError, data_path

PATH_COLOR = (220, 60, 220)
ACTION_COLOR = (240, 190, 240)


def _segments(points: np.ndarray) -> np.ndarray:
    return np.stack([points[:-1], points[1:]], axis=1)


class EpisodePlayback:
    def __init__(self, server: viser.ViserServer, root: str | Path, *, fps: int = 50) -> None:
        self.server, self.root, self.fps = server, Path(root), fps
        self.playing: int | None = None
        self.ghost_pos = np.zeros(3)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        gui = server.gui
        with gui.add_folder("Playback", expand_by_default=False):
            self.episode = gui.add_dropdown("Episode", options=["(none)"])
            self.play_button = gui.add_button("Play beside the vehicle")
            self.stop_button = gui.add_button("Stop playback")
            self.refresh_button = gui.add_button("Refresh list")
            self.line = gui.add_markdown("")
        self.play_button.on_click(lambda _: self._play_selected())
        self.stop_button.on_click(lambda _: self.stop())
        self.refresh_button.on_click(lambda _: self.refresh())
        self.ghost = server.scene.add_frame(
            "/playback/ee", axes_length=0.08, axes_radius=0.005, visible=False
        )
        self.refresh()

    def episodes(self) -> list[dict]:
        path = self.root / EPISODES_PATH
        if not path.exists():
            return []
        cols = ["episode_index", "tasks", "length", "success"]
        return pq.read_table(path, columns=cols).to_pylist()

    def refresh(self) -> None:
        rows = self.episodes()
        labels = [
            f"{r['episode_index']}: {r['tasks'][0]} ({r['length'] / self.fps:.1f} s"
            + {True: ", success)", False: ", failed)", None: ")"}[r["success"]]
            for r in rows
        ]
        self.episode.options = labels or ["(none)"]
        self.line.content = f"{len(rows)} episodes in `{self.root}`"

    def _play_selected(self) -> None:
        label = self.episode.value
        if label == "(none)":
            self.line.content = "no episode to play"
            return
        try:
            self.play(int(label.split(":")[0]))
        except DatasetError as exc:
            self.line.content = f"**cannot play:** {exc}"

    def play(self, index: int) -> None:
        """Draw episode ``index`` and move the ghost along it (in a thread)."""
        path = data_path(self.root, index)
        if not path.exists():
            raise DatasetError(f"episode {index} has no data file ({path})")
        t = pq.read_table(path, columns=["action", "observation.state"])
        state = np.array(t.column("observation.state").to_pylist(), float)
        action = np.array(t.column("action").to_pylist(), float)
        if len(state) < 2:
            raise DatasetError(f"episode {index} has {len(state)} rows: nothing to play")
        self.stop()
        scene = self.server.scene
        scene.add_line_segments(
            "/playback/path", _segments(state[:, :3]), colors=PATH_COLOR, thickness=0.006
        )
        scene.add_line_segments(
            "/playback/action", _segments(action[:, :3]), colors=ACTION_COLOR, thickness=0.003
        )
        self.playing = index
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._run, args=(state, self._stop), name="playback", daemon=True
        )
        self._thread.start()

    def _run(self, state: np.ndarray, stop: threading.Event) -> None:
        self.ghost.visible = True
        period = 1.0 / self.fps
        for k, row in enumerate(state):  # bounded by the episode's length
            if stop.is_set():
                break
            self.ghost.position = tuple(row[:3])
            self.ghost.wxyz = tuple(row[3:7])
            self.ghost_pos = row[:3].copy()
            if k % self.fps == 0:
                self.line.content = f"playing episode {self.playing}: {k / self.fps:.0f} s"
            stop.wait(period)
        self.line.content = f"episode {self.playing}: played"

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._thread = None

    def wait(self, timeout: float) -> None:
        if self._thread is not None:
            self._thread.join(timeout)
