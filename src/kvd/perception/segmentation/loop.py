"""The FR-UNet training loop that sim training (``train``) and fine-tuning (``finetune``) share:
BCE + Dice loss, Adam with cosine decay, one checkpoint per epoch, and resume from it.

A checkpoint holds only tensors, numbers, strings, lists and dicts, so it is read with
``torch.load(..., weights_only=True)``: loading one cannot run code (issue 33 item 6).
"""

from __future__ import annotations

import math
import pickle
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from kvd.atomic import check_zip, torch_save

CHECKPOINT_FORMAT = "kvd-frunet-checkpoint"
#: 2: marked with ``format`` / ``version``; 1 (no marker, kvd before these keys) still resumes.
CHECKPOINT_VERSION = 2


class BatchSampler(Protocol):
    """What the loop draws patches from (``PatchSampler``, ``finetune.MixedSampler``)."""

    def sample(self, rng: np.random.Generator, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """``(images, targets)`` float32 arrays (B, 1, P, P)."""
        ...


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
    sampler: BatchSampler,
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


def cosine_factor(total: int) -> Callable[[int], float]:
    """Learning-rate factor of step ``s`` of ``total``: cosine from 1 down to 0.05 (1/20)."""

    def factor(step: int) -> float:
        t = min(step, total) / max(total, 1)
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * t))

    return factor


def load_checkpoint(path: str | Path) -> dict:
    """Read a training checkpoint safely (``weights_only=True``: tensors and plain values only).

    Raises:
        ValueError: The file is damaged, is not a kvd FR-UNet checkpoint, or holds other Python
            objects (which would need an unpickler that can run code); says what to do.
    """
    path = Path(path)
    check_zip(path, "FR-UNet checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise ValueError(
            f"{path} holds Python objects besides tensors and numbers, which kvd does not "
            "unpickle (that could run code from the file); delete it to start the run over, "
            "or use another --out folder"
        ) from exc
    if not isinstance(ckpt, dict) or ckpt.get("format", CHECKPOINT_FORMAT) != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a kvd FR-UNet training checkpoint")
    if int(ckpt.get("version", 1)) > CHECKPOINT_VERSION:
        raise ValueError(
            f"{path} is a version {ckpt['version']} checkpoint; this kvd reads up to "
            f"{CHECKPOINT_VERSION}: update kvd or use another --out folder"
        )
    return ckpt


@dataclass(frozen=True)
class FitSchedule:
    """How long and how fast the loop trains.

    Attributes:
        epochs: Epochs of ``iterations_per_epoch`` steps; a checkpoint after each.
        iterations_per_epoch: Gradient steps per epoch.
        batch_size: Patches per step.
        learning_rate: Adam learning rate at the start (cosine decay to 1/20 of it).
        weight_decay: Adam L2 weight decay.
        seed: Seeds each epoch's patch draws and torch RNG.
        rng_salt: Extra entries of each epoch's numpy seed ``[seed, epoch, *rng_salt]`` (so two
            kinds of run with the same seed draw different patches).
    """

    epochs: int
    iterations_per_epoch: int
    batch_size: int
    learning_rate: float
    weight_decay: float
    seed: int
    rng_salt: tuple[int, ...] = ()

    @classmethod
    def of(cls, config: Any, **overrides: Any) -> FitSchedule:
        """The schedule of a run config with fields of these names (``SegTrainConfig``,
        ``SegFinetuneConfig``); ``overrides`` replace or add fields (``rng_salt``...)."""
        names = ("epochs", "iterations_per_epoch", "batch_size", "learning_rate")
        values = {name: getattr(config, name) for name in (*names, "weight_decay", "seed")}
        return cls(**{**values, **overrides})

    @property
    def total(self) -> int:
        """Gradient steps of the whole run."""
        return self.epochs * self.iterations_per_epoch


@dataclass
class FitResult:
    """What :func:`fit` returns.

    Attributes:
        history: Mean loss of each epoch (resumed epochs included).
        seconds: Training seconds over all sessions of the run.
        extra: The ``extra`` values, as stored when the run began (restored on resume).
    """

    history: list[float]
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)


def fit(
    model: nn.Module,
    sampler: BatchSampler,
    schedule: FitSchedule,
    checkpoint: str | Path,
    run: Mapping[str, Any],
    *,
    extra: Mapping[str, Any] | None = None,
    steps: Callable[..., list[float]] = train_iterations,
    differs: str = "config differs",
    desc: str = "train FR-UNet",
    progress: bool = True,
) -> FitResult:
    """Train ``model`` (in place) for ``schedule``, resuming from ``checkpoint`` when it exists.

    Builds Adam and the cosine schedule, then each epoch seeds numpy with
    ``[seed, epoch, *rng_salt]`` and torch with ``seed * 100003 + epoch`` (so a resumed run
    draws the same patches as an uninterrupted one), runs ``steps`` and writes the checkpoint
    atomically.

    Args:
        model: The network, on its training device.
        sampler: Batches of patches.
        schedule: Epochs, steps, learning rate, seeds.
        checkpoint: The checkpoint file.
        run: What identifies the run (plain values, e.g. ``{"config": ..., "data": hash}``):
            stored in the checkpoint; a checkpoint with other values is refused.
        extra: Plain values stored when the run begins and restored on resume (e.g. the loss
            before training).
        steps: The epoch's steps, called like :func:`train_iterations`.
        differs: What differs when ``run`` does not match, for the error message.
        desc: Progress bar label.
        progress: Show a tqdm bar.

    Raises:
        ValueError: The checkpoint belongs to another run, or cannot be read safely.
    """
    ckpt_path = Path(checkpoint)
    optimizer = torch.optim.Adam(
        model.parameters(), lr=schedule.learning_rate, weight_decay=schedule.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, cosine_factor(schedule.total))
    start_epoch, history, seconds = 0, [], 0.0
    stored = dict(extra or {})
    if ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        if any(ckpt.get(key) != value for key, value in run.items()):
            raise ValueError(
                f"{ckpt_path} belongs to a different run ({differs}); "
                "use another --out folder or delete it"
            )
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        start_epoch, history, seconds = ckpt["epoch"], list(ckpt["history"]), ckpt["seconds"]
        stored = {key: ckpt[key] for key in stored}

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=schedule.total, initial=start_epoch * schedule.iterations_per_epoch, desc=desc
        )
    for epoch in range(start_epoch, schedule.epochs):
        t0 = time.perf_counter()
        rng = np.random.default_rng([schedule.seed, epoch, *schedule.rng_salt])
        torch.manual_seed(schedule.seed * 100_003 + epoch)

        def tick(loss: float, epoch: int = epoch) -> None:
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", epoch=epoch + 1)

        losses = steps(
            model,
            optimizer,
            sampler,
            rng,
            schedule.iterations_per_epoch,
            schedule.batch_size,
            scheduler=scheduler,
            on_step=tick,
        )
        seconds += time.perf_counter() - t0
        history.append(float(np.mean(losses)))
        torch_save(
            {
                "format": CHECKPOINT_FORMAT,
                "version": CHECKPOINT_VERSION,
                **run,
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "epoch": epoch + 1,
                "history": history,
                "seconds": seconds,
                **stored,
            },
            ckpt_path,
        )
    if bar is not None:
        bar.close()
    return FitResult(history=history, seconds=seconds, extra=stored)
