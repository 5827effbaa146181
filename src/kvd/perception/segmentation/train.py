"""Patch-based FR-UNet training on sim frames (BCE + Dice, Adam), resumable from checkpoints."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from kvd.atomic import write_text
from kvd.perception.segmentation.dataset import (
    REFERENCE_WIDTH_PX,
    PatchConfig,
    PatchSampler,
    cached_working_frames,
    eval_seeds,
    training_seeds,
)
from kvd.perception.segmentation.frunet import FRUNet, FRUNetConfig
from kvd.perception.segmentation.loop import (
    FitSchedule,
    bce_dice_loss,
    cosine_factor,
    fit,
    train_iterations,
)
from kvd.perception.segmentation.weights import WEIGHTS_FORMAT, WEIGHTS_VERSION, save_weights

# Re-exported: their home is ``loop`` (the training loop) and ``weights`` (the weights file).
__all__ = [
    "WEIGHTS_FORMAT",
    "WEIGHTS_VERSION",
    "SegTrainConfig",
    "bce_dice_loss",
    "cosine_factor",
    "save_weights",
    "train_iterations",
    "train_segmenter",
]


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


def _training_data(
    config: SegTrainConfig, out_dir: Path, progress: bool
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Working-resolution training images and soft targets, cached in ``out_dir``."""
    return cached_working_frames(
        out_dir / "train_frames.npz",
        training_seeds(config.seed, config.images),
        config.working_width_px,
        config.frame_scale,
        progress=progress,
        desc="render train frames",
    )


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
    schedule = FitSchedule.of(config)
    ckpt_path = out / "checkpoint.pt"
    # train_iterations is looked up here, so that a test can stand in for it.
    result = fit(
        model,
        sampler,
        schedule,
        ckpt_path,
        {"config": config.to_dict()},
        steps=train_iterations,
        progress=progress,
    )
    history, seconds, total = result.history, result.seconds, schedule.total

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
