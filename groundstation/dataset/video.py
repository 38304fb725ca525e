"""One camera's video for one episode, encoded while it is recorded (PyAV / FFmpeg).

Frames go through a bounded queue to a worker thread that decodes the camera's JPEG and
encodes it (FFmpeg releases the GIL), so the recording loop never waits on the codec and there
is no encoding wait between episodes. Frame ``n`` gets pts ``n`` in a 1/fps time base: its
timestamp is exactly ``n / fps``, as LeRobot's format requires.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
from pathlib import Path

import av
import cv2
import numpy as np
from flyinghand.groundstation.dataset.stats import IMAGE_SAMPLE_EVERY, ImageStats

ENCODERS = {
    "h264": (
        "libx264",
        {"preset": "ultrafast", "tune": "zerolatency", "crf": "23", "threads": "1"},
    ),
    "av1": ("libsvtav1", {}),
}
"""info.json codec name -> (FFmpeg encoder, options). h264 by default: the only one that keeps
up on two cores beside the onboard loop (one thread per camera, no lookahead); LeRobot reads
both."""
KEYFRAME_INTERVAL = 10
"""Frames from one keyframe to the next (FFmpeg's gop_size; the encoder may add more at scene
cuts). A random frame decodes from the keyframe before it: at most this many packets. Chosen
from ``flyinghand bench seek`` (README "Recording episodes"): FFmpeg's default (250) made one
random frame cost ~105 decodes; 10 brings it near a JPEG's cost for a modest size increase."""
ENCODER_NICE = 10
"""Encoder threads run at this niceness (Linux: per thread): a lagging encoder only makes the
recorder wait, a starved control loop would fly worse."""


class VideoError(ValueError):
    pass


class VideoEncoder:
    def __init__(
        self,
        path: Path,
        width: int,
        height: int,
        fps: int,
        codec: str = "h264",
        depth: int = 256,
        keyframe_interval: int = KEYFRAME_INTERVAL,
    ) -> None:
        if codec not in ENCODERS:
            raise VideoError(f"unknown codec {codec!r} (have: {', '.join(ENCODERS)})")
        name, options = ENCODERS[codec]
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.width, self.height = path, width, height
        self._container = av.open(str(path), mode="w")
        self._stream = self._container.add_stream(name, rate=fps, options=dict(options))
        self._stream.width, self._stream.height = width, height
        self._stream.pix_fmt = "yuv420p"
        self._stream.codec_context.gop_size = keyframe_interval
        self._queue: queue.Queue[bytes | np.ndarray | None] = queue.Queue(maxsize=depth)
        self.frames = 0
        self.dropped = 0
        self.image_stats = ImageStats()
        """Of every IMAGE_SAMPLE_EVERY-th frame, as encoded (complete after ``close``)."""
        self._error: Exception | None = None
        self._thread = threading.Thread(target=self._run, name=f"encode-{path.name}", daemon=True)
        self._thread.start()

    def add(self, image: bytes | np.ndarray, timeout: float = 5.0) -> bool:
        """Queue a frame (JPEG bytes or an RGB array). A full queue makes the caller wait
        (up to ``timeout``) rather than drop it: a dropped frame would misalign video and
        data. False (and counted) only if the encoder is stuck that long."""
        if self._error is not None:
            raise VideoError(f"encoding {self.path} failed: {self._error}") from self._error
        try:
            self._queue.put(image, timeout=timeout)
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def _run(self) -> None:
        with contextlib.suppress(OSError):  # not Linux, or not allowed: run at normal priority
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), ENCODER_NICE)
        last: tuple[bytes | None, np.ndarray | None] = (None, None)
        try:
            while (item := self._queue.get()) is not None:
                if isinstance(item, np.ndarray):
                    rgb = item
                elif item is last[0]:
                    rgb = last[1]  # a 30 Hz camera in a 50 Hz dataset: the same frame again
                else:
                    rgb = _decode_jpeg(item)
                    last = (item, rgb)
                if rgb.shape[:2] != (self.height, self.width):
                    rgb = cv2.resize(rgb, (self.width, self.height))
                if self.frames % IMAGE_SAMPLE_EVERY == 0:
                    self.image_stats.add(rgb)
                frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
                frame.pts = self.frames
                self._container.mux(self._stream.encode(frame))
                self.frames += 1
        except Exception as exc:  # surfaced on the next add() or close()
            self._error = exc

    def abort(self) -> None:
        """Stop now, dropping queued frames (the take is being thrown away)."""
        with contextlib.suppress(queue.Empty):
            while True:
                self._queue.get_nowait()
        self._queue.put(None)
        self._thread.join()
        self._container.close()

    def close(self) -> int:
        """Flush and close; returns the frames written."""
        self._queue.put(None)
        self._thread.join()
        try:
            if self._error is None:
                self._container.mux(self._stream.encode(None))
        finally:
            self._container.close()
        if self._error is not None:
            raise VideoError(f"encoding {self.path} failed: {self._error}") from self._error
        return self.frames


def _decode_jpeg(jpeg: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise VideoError("a camera frame is not a decodable JPEG")
    return bgr[:, :, ::-1]


def read_frames(path: Path) -> list[np.ndarray]:
    """Every frame of a video as RGB arrays (for checks and tests)."""
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def read_frame(path: Path, index: int) -> tuple[np.ndarray, int]:
    """Frame ``index`` as RGB, the way a dataset loader reads one sample: open, seek to the
    keyframe at or before it, decode forward. Returns the frame and the packets decoded."""
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        step = 1 / (float(stream.average_rate) * float(stream.time_base))  # pts per frame
        pts = round(index * step)
        c.seek(pts, stream=stream, backward=True, any_frame=False)
        for packets, packet in enumerate(c.demux(stream), start=1):
            for frame in packet.decode():
                if frame.pts is not None and frame.pts >= pts - step / 2:
                    return frame.to_ndarray(format="rgb24"), packets
    raise VideoError(f"{path} has no frame {index}")


def keyframe_count(path: Path) -> int:
    with av.open(str(path)) as c:
        return sum(p.is_keyframe for p in c.demux(video=0) if p.size)


def count_frames(path: Path) -> tuple[int, list[float]]:
    """(frames, their timestamps in s) by decoding the whole file."""
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        times = [float(f.pts * stream.time_base) for f in c.decode(stream)]
    return len(times), times
