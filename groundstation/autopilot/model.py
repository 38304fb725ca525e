"""ACT: Action Chunking with Transformers (Zhao et al. 2023), the paper's policy.

A conditional VAE. Training: a transformer encoder over [CLS, state, action chunk] gives the
posterior mean and log-variance of a latent style variable z. The decoder side — a DETR-style
transformer — encodes [z, state, image tokens] (each camera's stride-32 ResNet features,
projected to ``hidden``, with 2-D sine positions; cameras side by side) and decodes K learned
queries into K actions. At inference z = 0, the prior mean. Positions are added to the tokens
once at the input rather than inside every attention layer (DETR's way); the network is
otherwise ACT's.
"""

from __future__ import annotations

import math

import torch
from flyinghand.groundstation.autopilot.backbone import make_backbone
from flyinghand.groundstation.autopilot.config import ACTConfig
from flyinghand.groundstation.autopilot.features import ACTION_GROUPS
from flyinghand.groundstation.autopilot.spaces import space
from torch import nn


def sine_1d(n: int, dim: int) -> torch.Tensor:
    """(n, dim) fixed sinusoidal positions."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    out = torch.zeros(n, dim)
    out[:, 0::2] = torch.sin(pos * freq)
    out[:, 1::2] = torch.cos(pos * freq[: dim // 2])
    return out


def sine_2d(h: int, w: int, dim: int) -> torch.Tensor:
    """(h * w, dim): half the channels encode the row, half the column (DETR)."""
    half = dim // 2
    rows = sine_1d(h, half)[:, None, :].expand(h, w, half)
    cols = sine_1d(w, dim - half)[None, :, :].expand(h, w, dim - half)
    return torch.cat([rows, cols], dim=-1).reshape(h * w, dim)


class ACT(nn.Module):
    def __init__(self, cfg: ACTConfig, cameras: int) -> None:
        super().__init__()
        state_dim = action_dim = space(cfg.space).dim  # one vector layout for both (spaces)
        self.cfg, self.cameras, self.action_dim = cfg, cameras, action_dim
        d = cfg.hidden

        def encoder(layers: int) -> nn.TransformerEncoder:
            layer = nn.TransformerEncoderLayer(
                d, cfg.heads, cfg.feedforward, cfg.dropout, batch_first=True
            )
            return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)

        # CVAE encoder (training only).
        self.vae_cls = nn.Parameter(torch.zeros(1, 1, d))
        self.vae_state = nn.Linear(state_dim, d)
        self.vae_action = nn.Linear(action_dim, d)
        self.vae_encoder = encoder(cfg.vae_encoder_layers)
        self.vae_out = nn.Linear(d, 2 * cfg.latent)
        self.register_buffer("vae_pos", sine_1d(cfg.chunk + 2, d)[None], persistent=False)
        # Policy.
        self.backbone = make_backbone(cfg.backbone, cfg.backbone_width, cfg.backbone_weights)
        self.image_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        self.camera_embed = nn.Parameter(torch.zeros(cameras, 1, d))
        self.latent_proj = nn.Linear(cfg.latent, d)
        self.state_proj = nn.Linear(state_dim, d)
        self.token_pos = nn.Parameter(torch.zeros(1, 2, d))
        self.encoder = encoder(cfg.encoder_layers)
        dec = nn.TransformerDecoderLayer(
            d, cfg.heads, cfg.feedforward, cfg.dropout, batch_first=True
        )
        self.decoder = nn.TransformerDecoder(dec, cfg.decoder_layers)
        self.queries = nn.Parameter(torch.randn(1, cfg.chunk, d) * 0.02)
        self.action_head = nn.Linear(d, action_dim)
        fh, fw = (-(-cfg.image_hw[0] // 32), -(-cfg.image_hw[1] // 32))
        self.register_buffer("image_pos", sine_2d(fh, fw, d)[None], persistent=False)

    def encode_latent(
        self, state: torch.Tensor, actions: torch.Tensor, is_pad: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b = state.shape[0]
        tokens = (
            torch.cat(
                [
                    self.vae_cls.expand(b, -1, -1),
                    self.vae_state(state)[:, None],
                    self.vae_action(actions),
                ],
                dim=1,
            )
            + self.vae_pos
        )
        pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=state.device), is_pad], 1)
        out = self.vae_encoder(tokens, src_key_padding_mask=pad)[:, 0]
        mu, logvar = self.vae_out(out).chunk(2, dim=-1)
        return mu, logvar

    def image_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """(B, C, 3, H, W) normalised images -> (B, C * h * w, hidden)."""
        b, c = images.shape[:2]
        feats = self.image_proj(self.backbone(images.flatten(0, 1)))  # (B*C, d, h, w)
        feats = feats.flatten(2).transpose(1, 2) + self.image_pos  # (B*C, h*w, d)
        feats = feats.reshape(b, c, -1, feats.shape[-1]) + self.camera_embed
        return feats.flatten(1, 2)

    def forward(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        actions: torch.Tensor | None = None,
        is_pad: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Normalised inputs -> (B, K, action_dim) normalised actions, mu, logvar (both None
        without ``actions``: inference, z = 0)."""
        b = state.shape[0]
        if actions is not None:
            assert is_pad is not None
            mu, logvar = self.encode_latent(state, actions, is_pad)
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        else:
            mu = logvar = None
            z = torch.zeros(b, self.cfg.latent, device=state.device)
        first = torch.stack([self.latent_proj(z), self.state_proj(state)], dim=1) + self.token_pos
        memory = self.encoder(torch.cat([first, self.image_tokens(images)], dim=1))
        out = self.decoder(self.queries.expand(b, -1, -1), memory)
        return self.action_head(out), mu, logvar


def act_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    is_pad: torch.Tensor,
    mu: torch.Tensor,
    logvar: torch.Tensor,
    kl_weight: float,
    groups: dict[str, slice] = ACTION_GROUPS,
) -> tuple[torch.Tensor, dict[str, float]]:
    """L1 over the real (unpadded) steps of the chunk + kl_weight x KL(q(z|s,a) || N(0, I)).
    The parts also hold the L1 of each of the space's ``groups`` (normalised units)."""
    l1, by_group = l1_by_group(pred, target, is_pad, groups)
    kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(-1).mean()
    loss = l1 + kl_weight * kl
    return loss, {"loss": loss.item(), "l1": l1.item(), "kl": kl.item(), **by_group}


def l1_by_group(
    pred: torch.Tensor,
    target: torch.Tensor,
    is_pad: torch.Tensor,
    groups: dict[str, slice] = ACTION_GROUPS,
) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean L1 over the unpadded steps: over all columns (a tensor, to train on) and per
    action group."""
    valid = (~is_pad).unsqueeze(-1).to(pred.dtype)
    err = torch.abs(pred - target) * valid
    steps = valid.sum().clamp(min=1)
    l1 = err.sum() / (steps * pred.shape[-1])
    seen = err.detach()  # reported, not trained on
    by_group = {
        name: float(seen[..., cols].sum() / (steps * (cols.stop - cols.start)))
        for name, cols in groups.items()
    }
    return l1, by_group
