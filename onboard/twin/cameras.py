"""Offscreen rendering of the twin's cameras, JPEG encoded.

Each capture renders from a snapshot of the plant's positions into the renderer's own MjData,
so the physics never waits for it. With ``separate_process=True`` (realtime) each camera's
renderer runs in a process of its own: MuJoCo's renderer and the JPEG encoder hold the GIL, and
in a thread they stalled the 100 Hz loop by tens of milliseconds; and one process rendering
both 640x480 cameras one after the other (~25 ms, more under load) missed every other 30 Hz
slot (20 frames/s), where two render side by side on two cores. A capture requested while the
previous one is still rendering is skipped, so frames never back up; both cameras are always
captured at the same state. ``separate_process=False`` (lockstep)
renders inline, deterministically. Needs MUJOCO_GL=egl (or osmesa) with no display.

Frames come back over a SOCK_SEQPACKET socket pair, one datagram per message: the loop sees a
frame only when all of it is there. (A multiprocessing pipe writes a message over 16 kB as a
header and then a body; a renderer preempted between the two left the 100 Hz loop blocked in
``recv`` for tens of milliseconds.)
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import time
from dataclasses import dataclass

import cv2
import mujoco
import numpy as np
from flyinghand.onboard.backend import CameraImage
from flyinghand.shared.channel import Channel
from flyinghand.shared.rotations import Array
from flyinghand.shared.vehicle import CameraParams


class CameraError(RuntimeError):
    """The offscreen renderer could not start or render."""


@dataclass(frozen=True)
class RenderedFrame:
    camera: str
    stamp: float
    width: int
    height: int
    jpeg: bytes
    render_ms: float


class _Renderer:
    def __init__(self, xml: str, cameras: tuple[CameraParams, ...], jpeg_quality: int) -> None:
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self.cameras = cameras
        self.quality = jpeg_quality
        try:
            self.renderers = {
                c.name: mujoco.Renderer(self.model, c.height, c.width) for c in cameras
            }
        except Exception as exc:
            raise CameraError(
                f"offscreen rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')}: "
                f"{exc}. Install Mesa (libegl1 libegl-mesa0 libgl1-mesa-dri) or pass "
                "--no-cameras"
            ) from exc

    def render(self, qpos: Array, stamp: float) -> list[RenderedFrame]:
        d = self.data
        d.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        frames = []
        for cam in self.cameras:
            t0 = time.perf_counter()
            r = self.renderers[cam.name]
            r.update_scene(d, camera=cam.name)
            rgb = r.render()
            ok, buf = cv2.imencode(
                ".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.quality]
            )
            if not ok:
                raise CameraError(f"JPEG encoding failed for camera {cam.name!r}")
            frames.append(
                RenderedFrame(
                    cam.name,
                    stamp,
                    cam.width,
                    cam.height,
                    buf.tobytes(),
                    (time.perf_counter() - t0) * 1e3,
                )
            )
        return frames

    def close(self) -> None:
        for r in self.renderers.values():
            r.close()


def _render_process(
    conn: Channel, xml: str, cameras: tuple[CameraParams, ...], quality: int, niceness: int
) -> None:
    if niceness:
        os.nice(niceness)
    # One rendering thread in Mesa's llvmpipe: leave the other core to the control loop.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        renderer = _Renderer(xml, cameras, quality)
    except Exception as exc:
        conn.send(f"{exc}")
        return
    conn.send("ready")
    while True:
        try:
            req = conn.recv()
            if req is None:
                break
            try:
                reply: object = renderer.render(*req)
            except Exception as exc:
                reply = f"render failed: {exc}"
            conn.send(reply)
        except (EOFError, OSError):
            break  # the parent went away: nothing left to render for
    renderer.close()


@dataclass
class _Worker:
    """One camera's render process."""

    proc: mp.process.BaseProcess
    conn: Channel
    busy: bool = False


class CameraRig:
    def __init__(
        self,
        xml: str,
        cameras: tuple[CameraParams, ...],
        *,
        separate_process: bool,
        jpeg_quality: int = 80,
        start_timeout_s: float = 60.0,
        niceness: int = 0,
    ) -> None:
        self.cameras = cameras
        self._seq = 0
        self._latest: dict[str, CameraImage] = {}
        self._capture_unix = -1.0
        """Wall-clock time of the capture in flight (one at a time)."""
        self.render_ms: list[float] = []
        self._inline: _Renderer | None = None
        self._workers: list[_Worker] = []
        if not separate_process:
            self._inline = _Renderer(xml, cameras, jpeg_quality)
            return
        ctx = mp.get_context("spawn")  # never fork a process that holds Zenoh or GL state
        for cam in cameras:
            conn, child = Channel.pair()
            proc = ctx.Process(
                target=_render_process,
                args=(child, xml, (cam,), jpeg_quality, niceness),
                daemon=True,
                name=f"twin-camera-{cam.name}",
            )
            proc.start()
            child.close()
            self._workers.append(_Worker(proc, conn))
        for cam, w in zip(cameras, self._workers, strict=True):
            if not w.conn.poll(start_timeout_s):
                self.close()
                raise CameraError(
                    f"camera process {cam.name!r} did not start within {start_timeout_s} s"
                )
            hello = w.conn.recv()
            if hello != "ready":
                self.close()
                raise CameraError(f"camera process {cam.name!r} failed to start: {hello}")

    def _store(self, frames: list[RenderedFrame]) -> None:
        for f in frames:
            self._seq += 1
            self.render_ms.append(f.render_ms)
            self._latest[f.camera] = CameraImage(
                f.camera, f.stamp, f.width, f.height, f.jpeg, self._seq, self._capture_unix
            )

    def _collect(self) -> None:
        for w in self._workers:
            while w.conn.poll(0.0):
                try:
                    result = w.conn.recv()
                except (EOFError, OSError) as exc:
                    raise CameraError(f"camera process {w.proc.name} died") from exc
                w.busy = False
                if isinstance(result, str):
                    raise CameraError(f"camera process {w.proc.name}: {result}")
                self._store(result)

    def capture(self, qpos: Array, stamp: float) -> bool:
        """Request frames of all cameras at this state. False if still busy with the last one."""
        if self._inline is not None:
            self._capture_unix = time.time()
            self._store(self._inline.render(np.array(qpos), stamp))
            return True
        self._collect()
        if any(w.busy for w in self._workers):
            return False
        dead = [w.proc.name for w in self._workers if not w.proc.is_alive()]
        if dead:
            raise CameraError(f"camera process(es) {', '.join(dead)} not running")
        self._capture_unix = time.time()
        q = np.array(qpos)
        for w in self._workers:
            w.conn.send((q, stamp))
            w.busy = True
        return True

    def take(self) -> list[CameraImage]:
        """Frames finished since the last call, newest per camera."""
        self._collect()
        frames = list(self._latest.values())
        self._latest.clear()
        return frames

    def close(self) -> None:
        if self._inline is not None:
            self._inline.close()
            self._inline = None
        for w in self._workers:
            with contextlib.suppress(OSError):
                w.conn.send(None)
        for w in self._workers:
            w.proc.join(timeout=5.0)
            if w.proc.is_alive():
                w.proc.kill()
            w.conn.close()
        self._workers = []
