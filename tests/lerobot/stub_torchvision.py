"""A stand-in for the three torchvision pieces LeRobot 0.4.4's dataset code calls.

Why: PyPI's torchvision for torch 2.13 is a CUDA build (``operator torchvision::nms does not
exist`` beside the CPU torch), and its CPU index is not reachable here. Stubbed:
``transforms.ToTensor`` (``image`` features: PIL -> float CHW in [0, 1]),
``set_video_backend`` and ``io.VideoReader`` (``video`` features with the "pyav" backend:
seek to the keyframe at or before a time, then iterate ``{"data": uint8 CHW, "pts": s}``),
backed by PyAV. LeRobot's own decode loop and timestamp tolerance check run unchanged.
Install before anything imports lerobot.
"""

from __future__ import annotations

import importlib.machinery
import sys
import types

import av
import numpy as np
import torch


class ToTensor:
    def __call__(self, pic) -> torch.Tensor:
        a = np.array(pic, copy=True)
        a = a[:, :, None] if a.ndim == 2 else a
        t = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).contiguous()
        return t.float().div(255) if t.dtype == torch.uint8 else t


class VideoReader:
    def __init__(self, src, stream: str = "video", num_threads: int = 0) -> None:
        self.container = av.open(str(src))
        self._stream = self.container.streams.video[0]
        self._frames = self.container.decode(self._stream)

    def seek(self, time_s: float, keyframes_only: bool = False) -> VideoReader:
        pts = int(round(max(float(time_s), 0.0) / self._stream.time_base))
        self.container.seek(pts, backward=True, any_frame=False, stream=self._stream)
        self._frames = self.container.decode(self._stream)
        return self

    def __iter__(self) -> VideoReader:
        return self

    def __next__(self) -> dict:
        frame = next(self._frames)
        data = torch.from_numpy(frame.to_ndarray(format="rgb24")).permute(2, 0, 1)
        return {"data": data, "pts": float(frame.pts * frame.time_base)}


def _module(name: str, package: bool = False) -> types.ModuleType:
    m = types.ModuleType(name)
    m.__spec__ = importlib.machinery.ModuleSpec(name, loader=None)  # find_spec must not raise
    if package:
        m.__path__ = []
    return m


def install() -> None:
    tv = _module("torchvision", package=True)
    tv.__version__ = "0.0.0+flyinghand.stub"
    backend = {"name": "pyav"}

    def set_video_backend(name: str) -> None:
        if name != "pyav":
            raise ValueError(f"the torchvision stub decodes with PyAV only, not {name!r}")
        backend["name"] = name

    tv.set_video_backend = set_video_backend
    tv.get_video_backend = lambda: backend["name"]
    tv.io, tv.transforms = _module("torchvision.io"), _module("torchvision.transforms", True)
    tv.io.VideoReader = VideoReader
    tv.transforms.ToTensor = ToTensor
    sys.modules |= {
        "torchvision": tv,
        "torchvision.io": tv.io,
        "torchvision.transforms": tv.transforms,
    }
