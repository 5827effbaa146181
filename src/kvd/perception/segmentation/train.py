"""Patch-based FR-UNet training on sim frames (BCE + Dice, Adam), resumable from checkpoints."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from kvd.atomic import atomic_write, torch_save, write_text
from kvd.perception.segmentation.dataset import (
    REFERENCE_WIDTH_PX,
    PatchConfig,
    PatchSampler,
    eval_seeds,
    sim_frames,
    to_working,
    training_seeds,
)
from kvd.perception.segmentation.frunet import FRUNet, FRUNetConfig

WEIGHTS_FORMAT = "kvd-frunet"
WEIGHTS_VERSION = 1


@dataclass(frozen=True)
class SegTrainConfig:
    """One segmentation training run.

    Attributes:
        images: Training frames (one random phantom each; the paper annotated 10 images).
        epochs: Epochs of ``iterations_per_epoch`` Adam steps; a checkpoint after each.
        iterations_per_epoch: Gradient steps per epoch.
        batch_size: Patches per step.
        patch: Patch size and sampling.
        base_channels: FR-UNet full-resolution channels (32 published; 8 by default for CPU
            training and inference speed, see the model card).
        dropout: FR-UNet dropout.
        learning_rate: Adam learning rate at the start (cosine decay to 1/20 of it).
        weight_decay: Adam L2 weight decay.
        working_width_px: Width frames are resized to before segmentation (612 = 1/4 of 2448).
        seed: Run seed: training phantoms, patches, initialisation.
        eval_frames: Held-out frames (unseen phantoms, fixed seeds) scored after training.
        frame_scale: Render the sim frames at this fraction of 2448x2048 (1.0 for real runs).
    """

    images: int = 10
    epochs: int = 12
    iterations_per_epoch: int = 40
    batch_size: int = 4
    patch: PatchConfig = field(default_factory=PatchConfig)
    base_channels: int = 8
    dropout: float = 0.2
    learning_rate: float = 2e-3
    weight_decay: float = 1e-5
    working_width_px: int = REFERENCE_WIDTH_PX // 4
    seed: int = 0
    eval_frames: int = 20
    frame_scale: float = 1.0

    def __post_init__(self) -> None:
        checks = {
            "images": (1, 1000),
            "epochs": (1, 100_000),
            "iterations_per_epoch": (1, 1_000_000),
            "batch_size": (1, 1024),
            "working_width_px": (16, 16384),
            "eval_frames": (0, 1000),
        }
        for name, (lo, hi) in checks.items():
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ValueError(f"SegTrainConfig.{name} must be in [{lo}, {hi}], got {value}")
        if not 0 < self.learning_rate <= 1:
            raise ValueError(
                f"SegTrainConfig.learning_rate must be in (0, 1], got {self.learning_rate}"
            )
        if not 0 <= self.weight_decay <= 1:
            raise ValueError(
                f"SegTrainConfig.weight_decay must be in [0, 1], got {self.weight_decay}"
            )
        if not 0.05 <= self.frame_scale <= 1.0:
            raise ValueError(
                f"SegTrainConfig.frame_scale must be in [0.05, 1], got {self.frame_scale}"
            )
        FRUNetConfig(base_channels=self.base_channels, dropout=self.dropout)  # validates

    @property
    def model_config(self) -> FRUNetConfig:
        """The network this run trains."""
        return FRUNetConfig(base_channels=self.base_channels, dropout=self.dropout)

    def to_dict(self) -> dict:
        """JSON-able dict (stored in checkpoints to refuse resuming a different run)."""
        return asdict(self)


def bce_dice_loss(logits: torch.Tensor, target: torch.Tensor, eps: float = 1.0) -> torch.Tensor:
    """Binary cross-entropy plus soft Dice loss (1 - Dice) over the whole batch.

    Works on any device (the public FR-UNet loss hard-codes ``.cuda()``).
    """
    bce = nn.functional.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum()
    soft_dice = (2 * inter + eps) / (p.sum() + target.sum() + eps)
    return bce + (1 - soft_dice)


def train_iterations(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    sampler: PatchSampler,
    rng: np.random.Generator,
    n: int,
    batch_size: int,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    on_step: Callable[[float], None] | None = None,
) -> list[float]:
    """Run ``n`` Adam steps on random patch batches (on the model's device); returns the loss
    of each step."""
    model.train()
    device = next(model.parameters()).device
    losses = []
    for _ in range(n):
        xs, ys = sampler.sample(rng, batch_size)
        x, y = torch.from_numpy(xs).to(device), torch.from_numpy(ys).to(device)
        loss = bce_dice_loss(model(x), y)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if scheduler is not None:
            scheduler.step()
        losses.append(float(loss.detach()))
        if on_step is not None:
            on_step(losses[-1])
    return losses


def save_weights(
    model: FRUNet, path: str | Path, working_width_px: int, meta: dict | None = None
) -> Path:
    """Write the shipped-weights file: fp16 state dict + network config + working width."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {  # on the CPU: the file loads on any machine, whatever device trained it
        k: (v.detach().cpu().half() if v.is_floating_point() else v.detach().cpu())
        for k, v in model.state_dict().items()
    }
    payload = {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "model": model.config.to_dict(),
        "working_width_px": int(working_width_px),
        "state_dict": state,
        "meta": meta or {},
    }
    torch_save(payload, path)
    return path


def _cosine(total: int) -> Callable[[int], float]:
    def factor(step: int) -> float:
        t = min(step, total) / max(total, 1)
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t))

    return factor


def _training_data(
    config: SegTrainConfig, out_dir: Path, progress: bool
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Working-resolution training images and soft targets, cached in ``out_dir``."""
    cache = out_dir / "train_frames.npz"
    if cache.exists():
        data = np.load(cache)
        return list(data["images"]), list(data["targets"])
    seeds = training_seeds(config.seed, config.images)
    frames = sim_frames(seeds, config.frame_scale, progress=progress, desc="render train frames")
    pairs = [to_working(f, m, config.working_width_px) for f, m in frames]
    images = np.stack([img for img, _ in pairs]).astype(np.float32)
    targets = np.stack([tgt for _, tgt in pairs if tgt is not None]).astype(np.float32)
    with atomic_write(cache) as handle:  # a killed run must not leave a truncated cache
        np.savez_compressed(handle, images=images, targets=targets, seeds=np.array(seeds))
    return list(images), list(targets)


def train_segmenter(
    config: SegTrainConfig,
    out_dir: str | Path,
    progress: bool = True,
    data: tuple[Sequence[np.ndarray], Sequence[np.ndarray]] | None = None,
    device: str = "cpu",
) -> dict:
    """Train FR-UNet, resuming from ``out_dir/checkpoint.pt`` when present, then evaluate.

    Writes ``checkpoint.pt`` after every epoch, ``frunet.pt`` (fp16 weights) at the end,
    ``train_frames.npz`` (the rendered training data) and ``eval.json``.

    Args:
        config: The run.
        out_dir: Output folder.
        progress: Show tqdm bars.
        data: Working-resolution ``(images, soft targets)`` to train on instead of sim frames
            (smoke runs on synthetic drawings); skips the held-out evaluation.
        device: Torch device of training and of the held-out evaluation (a resolved string,
            :func:`kvd.device.resolve_device`); checkpoints resume on any device.

    Returns:
        Summary dict: paths, final mean loss, iterations, seconds, and the held-out metrics
        (``seg_dice``, ``seg_cldice``, ``seg_ms``) when evaluated.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    images, targets = data if data is not None else _training_data(config, out, progress)
    sampler = PatchSampler(images, targets, config.patch)

    torch.manual_seed(config.seed)
    model = FRUNet(config.model_config).to(device)
    optimizer = torch.optim.Adam(
        model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    total = config.epochs * config.iterations_per_epoch
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _cosine(total))
    ckpt_path = out / "checkpoint.pt"
    start_epoch, history, seconds = 0, [], 0.0
    if ckpt_path.exists():
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        if ckpt["config"] != config.to_dict():
            raise ValueError(
                f"{ckpt_path} belongs to a different run (config differs); "
                "use another --out folder or delete it"
            )
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        start_epoch, history, seconds = ckpt["epoch"], ckpt["history"], ckpt["seconds"]

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=total, initial=start_epoch * config.iterations_per_epoch, desc="train FR-UNet"
        )
    for epoch in range(start_epoch, config.epochs):
        t0 = time.perf_counter()
        # Per-epoch seeds make a resumed run draw the same patches as an uninterrupted one.
        rng = np.random.default_rng([config.seed, epoch])
        torch.manual_seed(config.seed * 100_003 + epoch)

        def tick(loss: float, epoch: int = epoch) -> None:
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", epoch=epoch + 1)

        losses = train_iterations(
            model,
            optimizer,
            sampler,
            rng,
            config.iterations_per_epoch,
            config.batch_size,
            scheduler=scheduler,
            on_step=tick,
        )
        seconds += time.perf_counter() - t0
        history.append(float(np.mean(losses)))
        torch_save(
            {
                "config": config.to_dict(),
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "epoch": epoch + 1,
                "history": history,
                "seconds": seconds,
            },
            ckpt_path,
        )
    if bar is not None:
        bar.close()

    meta = {
        "seed": config.seed,
        "train_config": config.to_dict(),
        "train_seeds": training_seeds(config.seed, config.images) if data is None else [],
        "final_epoch_loss": history[-1] if history else None,
        "train_seconds": round(seconds, 1),
    }
    weights = save_weights(model, out / "frunet.pt", config.working_width_px, meta)
    summary: dict = {
        "weights": str(weights),
        "checkpoint": str(ckpt_path),
        "iterations": total,
        "final_epoch_loss": meta["final_epoch_loss"],
        "loss_history": history,
        "train_seconds": meta["train_seconds"],
    }
    if data is None and config.eval_frames > 0:
        from kvd.perception.segmentation.infer import VesselSegmenter, evaluate_segmentation

        metrics = evaluate_segmentation(
            VesselSegmenter(weights, device=device),
            seeds=eval_seeds(config.eval_frames),
            frame_scale=config.frame_scale,
            progress=progress,
        )
        summary.update(metrics)
        meta["eval"] = metrics
        save_weights(model, weights, config.working_width_px, meta)
    write_text(out / "eval.json", json.dumps(summary, indent=2) + "\n")
    return summary
