"""Per-dimension standardisation of state and action, with a std floor.

Images use fixed ImageNet statistics instead (a dataset's own pixel std can be tiny: a
documented cause of ACT policy collapse)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class Normalizer:
    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, x: np.ndarray, std_floor: float) -> Normalizer:
        x = np.asarray(x, float)
        if x.ndim != 2 or len(x) == 0 or not np.all(np.isfinite(x)):
            raise ValueError(f"cannot fit a normalizer to {x.shape} values (empty or non-finite)")
        return cls(x.mean(axis=0), np.maximum(x.std(axis=0), std_floor))

    def normalize(self, x):
        if isinstance(x, torch.Tensor):
            return (x - self._t(self.mean, x)) / self._t(self.std, x)
        return (np.asarray(x, float) - self.mean) / self.std

    def unnormalize(self, x):
        if isinstance(x, torch.Tensor):
            return x * self._t(self.std, x) + self._t(self.mean, x)
        return np.asarray(x, float) * self.std + self.mean

    @staticmethod
    def _t(a: np.ndarray, like: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(a, dtype=like.dtype, device=like.device)

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        return cls(np.asarray(d["mean"], float), np.asarray(d["std"], float))


def normalize_images(images: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) uint8 -> float, ImageNet-standardised."""
    x = images.float() / 255.0
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(3, 1, 1)
    return (x - mean) / std
