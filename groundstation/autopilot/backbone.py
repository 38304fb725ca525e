"""Image backbones: ResNet-18 (He et al. 2016) with GroupNorm, trained from scratch.

No torchvision beside this torch build, so the network is defined here, stage for stage as in
the paper. Both reference ACT implementations freeze BatchNorm statistics from ImageNet; with
no pretrained weights that leaves the network unnormalised, so GroupNorm (16 groups, or fewer
for narrow layers) stands in — the Diffusion Policy recipe. ``width`` scales every stage (64 is
the standard network); weights can be loaded from a local state_dict.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn


def _norm(channels: int) -> nn.GroupNorm:
    groups = 16 if channels % 16 == 0 and channels >= 32 else max(1, channels // 4)
    return nn.GroupNorm(groups, channels)


class BasicBlock(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = _norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = _norm(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _norm(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return torch.relu(y + (x if self.down is None else self.down(x)))


class ResNet18(nn.Module):
    """Stem + four stages of two basic blocks; returns the stride-32 feature map."""

    def __init__(self, width: int = 64) -> None:
        super().__init__()
        w = width
        self.stem = nn.Sequential(
            nn.Conv2d(3, w, 7, 2, 3, bias=False), _norm(w), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        stages, cin = [], w
        for i, cout in enumerate((w, 2 * w, 4 * w, 8 * w)):
            stride = 1 if i == 0 else 2
            stages.append(nn.Sequential(BasicBlock(cin, cout, stride), BasicBlock(cout, cout, 1)))
            cin = cout
        self.stages = nn.Sequential(*stages)
        self.out_channels = 8 * w

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.stages(self.stem(x))


def make_backbone(name: str, width: int, weights: str | None = None) -> ResNet18:
    if name != "resnet18":
        raise ValueError(f"unknown backbone {name!r} (have: resnet18)")
    net = ResNet18(width)
    if weights is not None:
        path = Path(weights)
        if not path.is_file():
            raise FileNotFoundError(f"backbone weights {path} do not exist")
        state = torch.load(path, map_location="cpu", weights_only=True)
        missing, unexpected = net.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"backbone weights {path} do not fit ResNet-18 (width {width}): "
                f"missing {missing[:3]}..., unexpected {unexpected[:3]}..."
            )
    return net
