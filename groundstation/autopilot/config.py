"""ACT hyperparameters, with the two named configurations.

``paper`` is the paper's (and original ACT's) model: hidden 512, feed-forward 3200, 8 heads,
4 encoder layers, chunk 100, latent 32, kl_weight 10, on full 480x640 camera images. The
decoder has one layer: the original code built 7 but used only the first one's output, so one
layer is the same network. ``tiny`` keeps every part (CVAE, transformer, ResNet-18 shape,
augmentation) at a size a 2-core CPU trains in a test.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace


@dataclass(frozen=True)
class ACTConfig:
    name: str
    hidden: int
    feedforward: int
    heads: int
    encoder_layers: int
    decoder_layers: int
    vae_encoder_layers: int
    chunk: int
    """K: actions predicted per query (50 Hz steps)."""
    latent: int
    kl_weight: float
    dropout: float
    image_hw: tuple[int, int]
    """Camera images are fed at this (height, width); JPEGs decode straight to it when it
    divides 480x640 by 1, 2, 4 or 8."""
    backbone: str = "resnet18"
    backbone_width: int = 64
    """Channels of ResNet-18's first stage (64 is the standard network)."""
    backbone_weights: str | None = None
    """Optional local state_dict for the backbone (no downloads here)."""
    lr: float = 1e-5
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    batch: int = 8
    grad_clip: float = 10.0
    shift_px: int = 4
    """Random-shift augmentation: pad by this many pixels (edge) and crop back, per image."""
    std_floor: float = 1e-2
    """State/action std below this is raised to it (near-constant dims would explode)."""
    space: str = "ee"
    """What the policy observes and commands: "ee" (the paper's) or "joint" (its baseline;
    ``spaces``)."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["image_hw"] = list(self.image_hw)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ACTConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown ACT config fields {unknown}")
        d = dict(d)
        d["image_hw"] = tuple(d["image_hw"])
        return cls(**d)


PAPER = ACTConfig(
    name="paper",
    hidden=512,
    feedforward=3200,
    heads=8,
    encoder_layers=4,
    decoder_layers=1,
    vae_encoder_layers=4,
    chunk=100,
    latent=32,
    kl_weight=10.0,
    dropout=0.1,
    image_hw=(480, 640),
)

TINY = ACTConfig(
    name="tiny",
    hidden=64,
    feedforward=128,
    heads=4,
    encoder_layers=2,
    decoder_layers=1,
    vae_encoder_layers=1,
    # 1 s at 50 Hz. The scripted demos pause 0.5-2 s (e.g. at the peg's stand-off before
    # insertion); with 20-step (0.4 s) chunks the overfit policy asked again mid-pause, saw
    # the same images and pose, answered "stay" and stalled 6 cm short of the hole. A chunk
    # that spans the pause carries it through, as ACT's chunking is meant to.
    chunk=50,
    latent=8,
    kl_weight=10.0,
    dropout=0.0,
    image_hw=(60, 80),
    backbone_width=8,
    lr=1e-3,
    lr_backbone=1e-3,
    batch=16,
    shift_px=2,
)

CONFIGS = {c.name: c for c in (PAPER, TINY)}


def named_config(name: str, **overrides: object) -> ACTConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown ACT config {name!r}: choose from {', '.join(CONFIGS)}")
    return replace(CONFIGS[name], **overrides) if overrides else CONFIGS[name]
