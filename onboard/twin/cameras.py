"""Offscreen rendering of the twin's cameras, JPEG encoded.

Each capture renders from a snapshot of the plant's positions into the rig's own MjData, so
the physics never waits for the renderer. ``threaded=True`` (realtime) renders in a worker
thread that owns the GL context; a camera whose previous frame is still rendering skips the
request, so frames never back up. ``threaded=False`` (lockstep) renders inline, deterministic.
Needs MUJOCO_GL=egl (or osmesa) on a machine with no display.
"""

from __future__ import annotations

import os
import queue
import threading

import cv2
import mujoco
import numpy as np

from flyinghand.onboard.backend import CameraImage
from flyinghand.shared.rotations import Array
from flyinghand.shared.vehicle import CameraParams

os.environ.setdefault("MUJOCO_GL", "egl")


class CameraError(RuntimeError):
    """The offscreen renderer could not start or render."""


class CameraRig:
    def __init__(self, model: mujoco.MjModel, cameras: tuple[CameraParams, ...], *,
                 threaded: bool, jpeg_quality: int = 80) -> None:
        self.model = model
        self.cameras = cameras
        self.threaded = threaded
        self.jpeg_quality = jpeg_quality
        self._data = mujoco.MjData(model)
        self._renderers: dict[str, mujoco.Renderer] = {}
        self._seq = 0
        self._lock = threading.Lock()
        self._latest: dict[str, CameraImage] = {}
        self._busy = False
        self._requests: queue.Queue[tuple[Array, Array, float] | None] = queue.Queue(maxsize=1)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self.render_ms: list[float] = []
        if threaded:
            ready = threading.Event()
            self._thread = threading.Thread(target=self._worker, args=(ready,), daemon=True,
                                            name="twin-cameras")
            self._thread.start()
            ready.wait(30.0)
            if self._error is not None:
                raise CameraError(f"camera worker failed to start: {self._error}") from self._error
        else:
            self._open()

    def _open(self) -> None:
        try:
            for cam in self.cameras:
                self._renderers[cam.name] = mujoco.Renderer(self.model, cam.height, cam.width)
        except Exception as exc:  # noqa: BLE001 - GL errors come in many types
            raise CameraError(
                f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {exc}. "
                "Install Mesa (libegl1 libegl-mesa0 libgl1-mesa-dri) or pass --no-cameras"
            ) from exc

    def _worker(self, ready: threading.Event) -> None:
        try:
            self._open()
        except BaseException as exc:  # noqa: BLE001
            self._error = exc
            ready.set()
            return
        ready.set()
        while True:
            req = self._requests.get()
            if req is None:
                break
            try:
                self._render(*req)
            except BaseException as exc:  # noqa: BLE001
                self._error = exc
            finally:
                self._busy = False
        for r in self._renderers.values():
            r.close()

    def _render(self, qpos: Array, act: Array, stamp: float) -> None:
        import time

        d = self._data
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        for cam in self.cameras:
            t0 = time.perf_counter()
            r = self._renderers[cam.name]
            r.update_scene(d, camera=cam.name)
            rgb = r.render()
            ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1],
                                   [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise CameraError(f"JPEG encoding failed for camera {cam.name!r}")
            self.render_ms.append((time.perf_counter() - t0) * 1e3)
            with self._lock:
                self._seq += 1
                self._latest[cam.name] = CameraImage(cam.name, stamp, cam.width, cam.height,
                                                     buf.tobytes(), self._seq)

    def capture(self, qpos: Array, act: Array, stamp: float) -> bool:
        """Request frames of all cameras at this state. False if the worker was still busy."""
        if self._error is not None:
            raise CameraError(f"camera rendering failed: {self._error}") from self._error
        if not self.threaded:
            self._render(qpos.copy(), act.copy(), stamp)
            return True
        if self._busy:
            return False
        self._busy = True
        self._requests.put((qpos.copy(), act.copy(), stamp))
        return True

    def take(self) -> list[CameraImage]:
        with self._lock:
            frames = list(self._latest.values())
            self._latest.clear()
        return frames

    def close(self) -> None:
        if self._thread is not None:
            self._busy = True
            try:
                self._requests.put(None, timeout=2.0)
            except queue.Full:
                pass
            self._thread.join(timeout=5.0)
            self._thread = None
        else:
            for r in self._renderers.values():
                r.close()
        self._renderers.clear()
