"""``flyinghand train``: fit ACT to recorded episodes.

Validation is split by episode. Every ``eval_every`` steps the validation L1 is measured the
way the policy flies (z = 0, no dropout, no augmentation) and the best checkpoint so far is
kept (``best.pt``); ``last.pt`` also holds the optimiser and the loss history, so ``--resume``
continues a run exactly where it stopped. ``loss.png`` plots the curves; ``train.json`` stores
the training configuration beside the checkpoints (the ACT config is in each checkpoint too).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from flyinghand.groundstation.autopilot.config import ACTConfig, named_config
from flyinghand.groundstation.autopilot.data import ChunkDataset, load_episodes, split_episodes
from flyinghand.groundstation.autopilot.model import ACT, act_loss, l1_by_group
from flyinghand.groundstation.autopilot.normalize import Normalizer, normalize_images
from flyinghand.groundstation.autopilot.policy import BEST, LAST, ACTPolicy, PolicyError
from flyinghand.groundstation.autopilot.spaces import EE, Space, space
from flyinghand.groundstation.autopilot.threads import use_threads
from flyinghand.groundstation.dataset.layout import DatasetError

VAL_SAMPLES = 256
"""Validation rows (fixed, evenly spread over the validation episodes)."""
CONSTANT_PTP = 1e-6
"""An action column that varies less than this over the training episodes is constant there:
the policy outputs its one value and learns nothing about it."""


def constant_columns(actions: np.ndarray, sp: Space = EE) -> list[str]:
    """The policy-vector columns (``sp.columns``) that never change in ``actions`` (N, dim)."""
    return [
        c for c, ptp in zip(sp.columns, np.ptp(actions, axis=0), strict=True) if ptp < CONSTANT_PTP
    ]


def constant_groups(columns: list[str], sp: Space = EE) -> set[str]:
    """The action groups all of whose columns are in ``columns`` (constant ones)."""
    return {g for g, cols in sp.groups.items() if set(sp.columns[cols]) <= set(columns)}


def constant_summary(columns: list[str], sp: Space = EE) -> list[str]:
    """One line per action group with constant columns: whole groups by name."""
    whole = constant_groups(columns, sp)
    lines = []
    for group, cols in sp.groups.items():
        same = [c for c in sp.columns[cols] if c in columns]
        if group in whole:
            lines.append(f"{group} constant in this dataset: not learned")
        elif same:
            lines.append(f"{group}: {', '.join(same)} constant in this dataset: not learned")
    return lines


@dataclass
class TrainResult:
    steps: int
    best_step: int
    best_loss: float
    """Validation L1 at the best step, or the training loss there without a split."""
    final_train_loss: float
    steps_per_s: float
    history: dict = field(default_factory=dict)
    constant: list[str] = field(default_factory=list)
    """Action columns constant over the training episodes (``constant_columns``)."""
    group_l1: dict[str, float] = field(default_factory=dict)
    """Training L1 per action group over the last 50 steps (normalised units)."""


def random_shift(images: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """(B, C, 3, H, W) uint8: each image shifted by up to ``pad`` px (edge padding)."""
    if pad <= 0:
        return images
    b, c, ch, h, w = images.shape
    flat = images.reshape(b * c, ch, h, w).float()
    padded = torch.nn.functional.pad(flat, (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (b * c,), generator=gen)
    dy = torch.randint(0, 2 * pad + 1, (b * c,), generator=gen)
    out = torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(b * c)])
    return out.reshape(b, c, ch, h, w)


def _batch(ds: ChunkDataset, idx, device: str) -> dict[str, torch.Tensor]:
    items = [ds[int(i)] for i in idx]
    return {k: torch.stack([it[k] for it in items]).to(device) for k in items[0]}


class Trainer:
    def __init__(
        self,
        cfg: ACTConfig,
        train_ds: ChunkDataset,
        val_ds: ChunkDataset | None,
        state_norm: Normalizer,
        action_norm: Normalizer,
        device: str,
        seed: int,
        workers: int = 0,
    ) -> None:
        """``workers`` > 0 decodes batches in that many DataLoader processes (a GPU outruns one
        thread decoding 640x480 JPEGs); 0 decodes in this thread, reproducibly (resume
        continues the exact sample sequence)."""
        torch.manual_seed(seed)
        self.cfg, self.device = cfg, device
        self._loader = None
        if workers > 0:
            sampler = torch.utils.data.RandomSampler(
                train_ds,
                replacement=True,
                num_samples=2**31 - 1,
                generator=torch.Generator().manual_seed(seed),
            )
            self._loader = iter(
                torch.utils.data.DataLoader(
                    train_ds,
                    batch_size=cfg.batch,
                    sampler=sampler,
                    num_workers=workers,
                    persistent_workers=True,
                    pin_memory=device == "cuda",
                )
            )
        self.train_ds, self.val_ds = train_ds, val_ds
        self.model = ACT(cfg, len(train_ds.cams)).to(device)
        self.state_norm, self.action_norm = state_norm, action_norm
        backbone = [p for n, p in self.model.named_parameters() if n.startswith("backbone.")]
        rest = [p for n, p in self.model.named_parameters() if not n.startswith("backbone.")]
        self.opt = torch.optim.AdamW(
            [{"params": rest, "lr": cfg.lr}, {"params": backbone, "lr": cfg.lr_backbone}],
            weight_decay=cfg.weight_decay,
        )
        self.gen = torch.Generator().manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.step = 0
        self.history: dict[str, list] = {"step": [], "train": [], "val_step": [], "val": []}
        self.groups = space(cfg.space).groups
        for g in self.groups:  # L1 per action group (normalised units), training and validation
            self.history[f"train_{g}"], self.history[f"val_{g}"] = [], []

    def _prepare(self, b: dict[str, torch.Tensor], augment: bool) -> tuple:
        images = b["images"]
        if augment:
            images = random_shift(images.cpu(), self.cfg.shift_px, self.gen).to(self.device)
        return (
            normalize_images(images),
            self.state_norm.normalize(b["state"]),
            self.action_norm.normalize(b["actions"]),
            b["is_pad"],
        )

    def train_step(self) -> dict[str, float]:
        self.model.train()
        if self._loader is not None:
            batch = {k: v.to(self.device, non_blocking=True) for k, v in next(self._loader).items()}
        else:
            idx = self.rng.integers(0, len(self.train_ds), self.cfg.batch)
            batch = _batch(self.train_ds, idx, self.device)
        images, state, actions, is_pad = self._prepare(batch, True)
        pred, mu, logvar = self.model(images, state, actions, is_pad)
        loss, parts = act_loss(pred, actions, is_pad, mu, logvar, self.cfg.kl_weight, self.groups)
        if not math.isfinite(parts["loss"]):
            raise FloatingPointError(f"training loss is {parts['loss']} at step {self.step}")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        self.step += 1
        self.history["step"].append(self.step)
        self.history["train"].append(parts["loss"])
        for g in self.groups:
            self.history[f"train_{g}"].append(parts[g])
        return parts

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        """Mean L1 over the validation rows, predicted as in flight (z = 0): ``l1`` over all
        columns and one per action group (weighted by each batch's unpadded steps)."""
        assert self.val_ds is not None
        self.model.eval()
        n = len(self.val_ds)
        rows = np.unique(np.linspace(0, n - 1, min(VAL_SAMPLES, n)).astype(int))
        sums = dict.fromkeys(("l1", *self.groups), 0.0)
        weight = 0.0
        for start in range(0, len(rows), 32):
            images, state, actions, is_pad = self._prepare(
                _batch(self.val_ds, rows[start : start + 32], self.device), False
            )
            pred, _, _ = self.model(images, state)
            l1, groups = l1_by_group(pred, actions, is_pad, self.groups)
            steps = float((~is_pad).sum())
            for k, v in {"l1": float(l1), **groups}.items():
                sums[k] += v * steps
            weight += steps
        return {k: v / max(weight, 1.0) for k, v in sums.items()}

    def policy(self, meta: dict) -> ACTPolicy:
        return ACTPolicy(self.model, self.train_ds_cameras, self.state_norm, self.action_norm, meta)

    @property
    def train_ds_cameras(self) -> list[str]:
        return list(self.train_ds.cams)

    def save_last(self, path: Path, meta: dict, **extra: object) -> None:
        ck = self.policy(meta).checkpoint(
            **extra,
            optimizer=self.opt.state_dict(),
            step=self.step,
            history=self.history,
            rng=self.rng.bit_generator.state,
            gen=self.gen.get_state(),
        )
        tmp = path.with_suffix(".tmp")
        torch.save(ck, tmp)
        tmp.replace(path)

    def restore(self, ck: dict) -> None:
        self.model.load_state_dict(ck["model"])
        self.opt.load_state_dict(ck["optimizer"])
        self.step, self.history = int(ck["step"]), self.history | ck["history"]
        self.rng.bit_generator.state = ck["rng"]
        self.gen.set_state(ck["gen"])


def plot_losses(history: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, by_group) = plt.subplots(1, 2, figsize=(12, 4), dpi=100)
    train = np.asarray(history["train"], float)
    w = max(1, len(train) // 50)

    def smooth(values: list) -> np.ndarray:
        return np.convolve(np.asarray(values, float), np.ones(w) / w, mode="valid")

    if len(train):
        ax.plot(history["step"][w - 1 :], smooth(train), label=f"train loss (L1 + KL, mean of {w})")
    if history["val"]:
        ax.plot(history["val_step"], history["val"], "o-", label="validation L1 (z = 0)")
    groups = [k[len("train_") :] for k in history if k.startswith("train_")]
    for i, g in enumerate(groups):
        colour = f"C{i}"
        if len(history.get(f"train_{g}", [])) >= w:
            by_group.plot(
                history["step"][w - 1 :],
                smooth(history[f"train_{g}"]),
                colour,
                label=f"train L1 {g}",
            )
        if history.get(f"val_{g}"):
            by_group.plot(
                history["val_step"], history[f"val_{g}"], f"{colour}o--", label=f"validation L1 {g}"
            )
    by_group.set_title("L1 per action group (normalised)")
    for a in (ax, by_group):
        a.set_xlabel("step")
        a.set_yscale("log")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def train(
    dataset: str | Path,
    out: str | Path,
    cfg: ACTConfig,
    steps: int,
    *,
    device: str = "cpu",
    val_fraction: float = 0.1,
    seed: int = 0,
    resume: bool = False,
    eval_every: int = 200,
    progress: bool = True,
    threads: int | None = None,
    workers: int = 0,
) -> TrainResult:
    use_threads(threads)
    dataset, out = Path(dataset), Path(out)
    if steps <= 0:
        raise ValueError(f"--steps must be positive, got {steps}")
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(
            f"--device cuda: no CUDA device here (this torch build: {torch.__version__})"
        )
    last = out / LAST
    if last.exists() and not resume:
        raise FileExistsError(
            f"{out} already holds a training run: pass --resume to continue "
            "it, or choose another --out"
        )
    sp = space(cfg.space)
    episodes = load_episodes(dataset, cfg.image_hw, space=sp)
    if not episodes:
        raise DatasetError(f"{dataset} holds no episodes")
    train_idx, val_idx = split_episodes([e.index for e in episodes], val_fraction, seed)
    by_index = {e.index: e for e in episodes}
    train_eps = [by_index[i] for i in train_idx]
    state_norm = Normalizer.fit(np.concatenate([e.state for e in train_eps]), cfg.std_floor)
    actions = np.concatenate([e.action for e in train_eps])
    action_norm = Normalizer.fit(actions, cfg.std_floor)
    constant = constant_columns(actions, sp)
    learned = [g for g in sp.groups if g not in constant_groups(constant, sp)]  # progress bar
    train_ds = ChunkDataset(train_eps, cfg.chunk, cfg.image_hw)
    val_ds = (
        ChunkDataset([by_index[i] for i in val_idx], cfg.chunk, cfg.image_hw) if val_idx else None
    )
    trainer = Trainer(cfg, train_ds, val_ds, state_norm, action_norm, device, seed, workers)
    meta = {
        "dataset": str(dataset.resolve()),
        "train_episodes": train_idx,
        "val_episodes": val_idx,
        "seed": seed,
        "constant_action_columns": constant,
        "space": sp.name,
        "command_lag_rows": episodes[0].lag_rows,
    }
    best_loss, best_step = math.inf, 0
    if resume and last.exists():
        ck = torch.load(last, map_location=device, weights_only=False)
        if ck["config"] != cfg.to_dict():
            differ = sorted(k for k, v in cfg.to_dict().items() if ck["config"].get(k) != v)
            raise PolicyError(
                f"{last} was trained with config {ck['config']['name']!r} and other settings "
                f"({', '.join(differ)}): resume it with the same --config and --space"
            )
        trainer.restore(ck)
        best_loss, best_step = ck.get("best_loss", math.inf), ck.get("best_step", 0)
    out.mkdir(parents=True, exist_ok=True)
    (out / "train.json").write_text(
        json.dumps(
            {
                "config": cfg.to_dict(),
                "steps": steps,
                "device": device,
                "val_fraction": val_fraction,
                **meta,
            },
            indent=2,
        )
    )
    from tqdm import tqdm

    bar = tqdm(
        total=steps,
        initial=trainer.step,
        disable=not progress,
        unit="step",
        desc=f"train {cfg.name}",
    )
    t0, s0 = time.perf_counter(), trainer.step
    recent: list[dict[str, float]] = []
    try:
        while trainer.step < steps:
            parts = trainer.train_step()
            recent = [*recent, parts][-50:]
            bar.update(1)
            mean = {k: float(np.mean([p[k] for p in recent])) for k in ("loss", *sp.groups)}
            bar.set_postfix(
                loss=f"{mean['loss']:.4f}",
                **{g[:3]: f"{mean[g]:.4f}" for g in learned},
                best=f"{best_loss:.4f}",
            )
            if trainer.step % eval_every == 0 or trainer.step == steps:
                if val_ds is not None:
                    val = trainer.validate()
                    score = val["l1"]
                    trainer.history["val_step"].append(trainer.step)
                    trainer.history["val"].append(score)
                    for g in sp.groups:
                        trainer.history[f"val_{g}"].append(val[g])
                else:
                    score = mean["loss"]
                if score < best_loss:
                    best_loss, best_step = score, trainer.step
                    pol = trainer.policy(meta | {"step": trainer.step, "score": score})
                    torch.save(pol.checkpoint(), out / BEST)
                trainer.save_last(last, meta, best_loss=best_loss, best_step=best_step)
                plot_losses(trainer.history, out / "loss.png")
    finally:
        bar.close()
    rate = (trainer.step - s0) / max(time.perf_counter() - t0, 1e-9)
    (out / "history.json").write_text(json.dumps(trainer.history))
    return TrainResult(
        trainer.step,
        best_step,
        best_loss,
        float(np.mean([p["loss"] for p in recent])) if recent else math.nan,
        rate,
        trainer.history,
        constant,
        {g: float(np.mean([p[g] for p in recent])) for g in sp.groups} if recent else {},
    )


def run_train(args: argparse.Namespace) -> int:
    overrides: dict[str, object] = {"space": args.space}
    if args.batch:
        overrides["batch"] = args.batch
    cfg = named_config(args.config, **overrides)
    res = train(
        args.dataset,
        args.out,
        cfg,
        args.steps,
        device=args.device,
        val_fraction=args.val_fraction,
        seed=args.seed,
        resume=args.resume,
        eval_every=args.eval_every,
        progress=not args.no_progress,
        threads=args.threads,
        workers=args.workers,
    )
    what = "validation L1" if res.history.get("val") else "training loss (no validation split)"
    print(
        f"trained {res.steps} steps ({res.steps_per_s:.2f} steps/s); best {what} "
        f"{res.best_loss:.4f} at step {res.best_step}; final training loss "
        f"{res.final_train_loss:.4f}"
    )
    if res.group_l1:
        groups = ", ".join(f"{g} {v:.4f}" for g, v in res.group_l1.items())
        print(f"training L1 per action group (normalised, last 50 steps): {groups}")
    for line in constant_summary(res.constant, space(cfg.space)):
        print(line)
    print(f"policy: {Path(args.out) / BEST}   curves: {Path(args.out) / 'loss.png'}")
    return 0
