"""A trained ACT policy: model + its normalisers + config, saved as one checkpoint file.

``ACTPolicy.predict_raw`` takes what flight provides — each camera's JPEG and the raw state of
the policy's space (``spaces``: the measured EE pose as [pos, quat, gripper], or the
configuration) — and returns the next K actions at 50 Hz in the space's representation;
``predict`` (EE-space policies, the live autopilot's) returns them as [pos, quat, gripper] rows.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from flyinghand.groundstation.autopilot.config import ACTConfig
from flyinghand.groundstation.autopilot.errors import PolicyError
from flyinghand.groundstation.autopilot.features import decode_camera, from_policy
from flyinghand.groundstation.autopilot.model import ACT
from flyinghand.groundstation.autopilot.normalize import Normalizer, normalize_images
from flyinghand.groundstation.autopilot.spaces import EE, Space, space
from flyinghand.groundstation.autopilot.threads import use_threads

BEST = "best.pt"
LAST = "last.pt"
FORMAT = "flyinghand-act-1"


class ACTPolicy:
    def __init__(
        self,
        model: ACT,
        cameras: list[str],
        state_norm: Normalizer,
        action_norm: Normalizer,
        meta: dict | None = None,
    ) -> None:
        self.model = model.eval()
        self.cfg: ACTConfig = model.cfg
        self.cameras = cameras
        """Camera feature keys (``observation.images.<name>``), in the model's order."""
        self.state_norm, self.action_norm = state_norm, action_norm
        self.meta = meta or {}
        self.space: Space = space(self.cfg.space)

    @property
    def camera_names(self) -> list[str]:
        return [c.rsplit(".", 1)[-1] for c in self.cameras]

    def checkpoint(self, **extra: object) -> dict:
        return {
            "format": FORMAT,
            "config": self.cfg.to_dict(),
            "cameras": self.cameras,
            "state_norm": self.state_norm.to_dict(),
            "action_norm": self.action_norm.to_dict(),
            "model": self.model.state_dict(),
            "meta": self.meta,
            **extra,
        }

    @classmethod
    def load(cls, path: str | Path, device: str = "cpu", threads: int | None = None) -> ACTPolicy:
        """From a checkpoint file or a training run's folder (its best checkpoint); sets
        torch's CPU threads (``threads.use_threads``)."""
        use_threads(threads)
        path = Path(path)
        if path.is_dir():
            path = path / BEST
        if not path.is_file():
            raise PolicyError(f"no policy checkpoint at {path}")
        try:
            ck = torch.load(path, map_location=device, weights_only=False)
        except Exception as exc:
            raise PolicyError(f"{path} is not a readable checkpoint ({exc})") from exc
        if not isinstance(ck, dict) or ck.get("format") != FORMAT:
            raise PolicyError(f"{path} is not a flyinghand ACT checkpoint")
        cfg = ACTConfig.from_dict(ck["config"])
        model = ACT(cfg, len(ck["cameras"])).to(device)
        model.load_state_dict(ck["model"])
        return cls(
            model,
            list(ck["cameras"]),
            Normalizer.from_dict(ck["state_norm"]),
            Normalizer.from_dict(ck["action_norm"]),
            ck.get("meta"),
        )

    def predict(self, jpegs: dict[str, bytes], state8: np.ndarray) -> np.ndarray:
        """(K, 8) targets [pos, quat, gripper] from each camera's JPEG (keyed by camera name)
        and the measured EE pose [pos, quat, gripper]: an EE-space policy's."""
        if self.space is not EE:
            raise PolicyError(
                f"this policy acts in {self.space.name} space; the live autopilot flies "
                "EE-space policies (joint space is the benchmark's baseline)"
            )
        return from_policy(self.predict_raw(jpegs, state8))

    @torch.no_grad()
    def predict_raw(self, jpegs: dict[str, bytes], state: np.ndarray) -> np.ndarray:
        """(K, dim) actions in the policy's representation (``spaces``) from the space's raw
        state (``Space.raw_state``)."""
        missing = [n for n in self.camera_names if n not in jpegs]
        if missing:
            raise PolicyError(f"no image from camera(s) {missing} for the policy")
        state = np.asarray(state, float)
        n = self.space.raw_dim
        if state.shape != (n,) or not np.all(np.isfinite(state)):
            raise PolicyError(
                f"the {self.space.name}-space state must be {n} finite numbers, got {state!r}"
            )
        img, st = self.inputs(jpegs, state)
        out, _, _ = self.model(img, st)
        return self.action_norm.unnormalize(out[0].double().cpu().numpy())

    def inputs(self, jpegs: dict[str, bytes], state: np.ndarray) -> tuple[torch.Tensor, ...]:
        """What the network sees in flight: (1, C, 3, H, W) normalised images and (1, dim)
        normalised state, on the model's device (training builds the same: tested)."""
        images = np.stack([decode_camera(jpegs[n], self.cfg.image_hw) for n in self.camera_names])
        device = next(self.model.parameters()).device
        img = normalize_images(torch.from_numpy(images).permute(0, 3, 1, 2)[None].to(device))
        policy_state = self.state_norm.normalize(self.space.to_policy(state))
        st = torch.as_tensor(policy_state, dtype=torch.float32)
        return img, st[None].to(device)
