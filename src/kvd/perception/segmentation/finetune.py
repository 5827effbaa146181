"""FR-UNet on a user's labelled frames: fine-tuning from the shipped (or any) weights, or from
scratch, with a held-out split, optional sim frames mixed in, resume, and a model card."""

from __future__ import annotations

import hashlib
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
    to_working,
    training_seeds,
)
from kvd.perception.segmentation.frunet import FRUNet, FRUNetConfig, pad_to_multiple
from kvd.perception.segmentation.loop import FitSchedule, bce_dice_loss, fit, train_iterations
from kvd.perception.segmentation.weights import DEFAULT_WEIGHTS, load_weights, save_weights

Pair = tuple[np.ndarray, np.ndarray]  # (frame uint8 (H, W), mask bool (H, W))


@dataclass(frozen=True)
class SegFinetuneConfig:
    """One fine-tuning (or from-scratch) run on labelled frames.

    Attributes:
        init: ``"shipped"`` (the packaged weights), ``"scratch"`` (a new network) or the path
            of a kvd FR-UNet weights file.
        epochs: Epochs of ``iterations_per_epoch`` steps; a checkpoint after each.
        iterations_per_epoch: Gradient steps per epoch.
        batch_size: Patches per step.
        patch: Patch size and sampling.
        learning_rate: Adam learning rate at the start (cosine decay to 1/20); None: 5e-4
            when starting from weights, 2e-3 from scratch (the sim training's).
        weight_decay: Adam L2 weight decay.
        base_channels: Network width (``scratch`` only; weights carry their own).
        working_width_px: Working width (``scratch`` only; weights carry their own).
        val_fraction: Share of the labelled frames held out for the final Dice / clDice
            (at least one frame when > 0 and there are two or more); 0: none.
        mix_sim: Share of each batch drawn from simulated frames of random phantoms (the
            training randomization) instead of the user's frames, in [0, 1).
        sim_images: Simulated frames rendered for ``mix_sim``.
        seed: Split, patches and initialisation.
    """

    init: str = "shipped"
    epochs: int = 10
    iterations_per_epoch: int = 40
    batch_size: int = 4
    patch: PatchConfig = field(default_factory=PatchConfig)
    learning_rate: float | None = None
    weight_decay: float = 1e-5
    base_channels: int = 8
    working_width_px: int = REFERENCE_WIDTH_PX // 4
    val_fraction: float = 0.2
    mix_sim: float = 0.0
    sim_images: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("epochs", 1, 100_000),
            ("iterations_per_epoch", 1, 1_000_000),
            ("batch_size", 1, 1024),
            ("sim_images", 1, 1000),
            ("working_width_px", 16, 16384),
        ):
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ValueError(f"SegFinetuneConfig.{name} must be in [{lo}, {hi}], got {value}")
        if self.learning_rate is not None and not 0 < self.learning_rate <= 1:
            raise ValueError(
                f"SegFinetuneConfig.learning_rate must be in (0, 1], got {self.learning_rate}"
            )
        if not 0 <= self.val_fraction < 1:
            raise ValueError(
                f"SegFinetuneConfig.val_fraction must be in [0, 1), got {self.val_fraction}"
            )
        if not 0 <= self.mix_sim < 1:
            raise ValueError(f"SegFinetuneConfig.mix_sim must be in [0, 1), got {self.mix_sim}")
        if not self.init:
            raise ValueError("SegFinetuneConfig.init must be 'shipped', 'scratch' or a path")
        FRUNetConfig(base_channels=self.base_channels)  # validates

    @property
    def lr(self) -> float:
        """The learning rate used."""
        if self.learning_rate is not None:
            return self.learning_rate
        return 2e-3 if self.init == "scratch" else 5e-4

    def to_dict(self) -> dict:
        """JSON-able dict (stored in checkpoints)."""
        return asdict(self)


def data_fingerprint(pairs: Sequence[Pair]) -> str:
    """A hash of frames and masks (a checkpoint resumes only on the same data)."""
    h = hashlib.sha1()
    for frame, mask in pairs:
        h.update(np.ascontiguousarray(frame).tobytes())
        h.update(np.packbits(np.asarray(mask, bool)).tobytes())
    return h.hexdigest()[:16]


class MixedSampler:
    """Patches from the user's frames, a share ``sim_fraction`` of them from sim frames."""

    def __init__(self, user: PatchSampler, sim: PatchSampler | None, sim_fraction: float):
        self.user, self.sim, self.sim_fraction = user, sim, sim_fraction

    def sample(self, rng: np.random.Generator, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """A batch like :meth:`PatchSampler.sample`."""
        n_sim = int(rng.binomial(batch_size, self.sim_fraction)) if self.sim is not None else 0
        if n_sim == 0:
            return self.user.sample(rng, batch_size)
        if n_sim == batch_size:
            assert self.sim is not None
            return self.sim.sample(rng, batch_size)
        xu, yu = self.user.sample(rng, batch_size - n_sim)
        assert self.sim is not None
        xs, ys = self.sim.sample(rng, n_sim)
        return np.concatenate([xu, xs]), np.concatenate([yu, ys])


def _initial_model(config: SegFinetuneConfig) -> tuple[FRUNet, int, str]:
    """(model, working width, where it came from)."""
    if config.init == "scratch":
        torch.manual_seed(config.seed)
        return (
            FRUNet(FRUNetConfig(base_channels=config.base_channels)),
            config.working_width_px,
            "scratch",
        )
    path = DEFAULT_WEIGHTS if config.init == "shipped" else Path(config.init)
    model, info = load_weights(path)
    model = model.to(memory_format=torch.contiguous_format)
    return model, int(info["working_width_px"]), str(path)


def image_loss(model: FRUNet, images: Sequence[np.ndarray], targets: Sequence[np.ndarray]) -> float:
    """Mean BCE + Dice loss of whole working images (eval mode: no dropout)."""
    was_training = model.training
    model.eval()
    losses = []
    with torch.inference_mode():
        for img, tgt in zip(images, targets, strict=True):
            x, (h, w) = pad_to_multiple(torch.from_numpy(img)[None, None])
            logits = model(x)[:, :, :h, :w]
            losses.append(float(bce_dice_loss(logits, torch.from_numpy(tgt)[None, None])))
    model.train(was_training)
    return float(np.mean(losses))


def _sim_working(
    config: SegFinetuneConfig, width: int, out: Path, progress: bool
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    return cached_working_frames(
        out / f"sim_frames_{config.seed}_{config.sim_images}_{width}.npz",
        training_seeds(config.seed, config.sim_images),
        width,
        1.0,
        progress=progress,
        desc="render sim frames",
    )


def finetune_segmenter(
    config: SegFinetuneConfig,
    train: Sequence[Pair],
    out_dir: str | Path,
    val: Sequence[Pair] = (),
    progress: bool = True,
    data_note: str = "",
) -> dict:
    """Fine-tune (or train) FR-UNet on labelled frames; resumes from ``out_dir/checkpoint.pt``.

    Writes ``checkpoint.pt`` after every epoch, then ``frunet.pt`` (fp16 weights, usable as
    ``--seg-weights``), ``frunet.md`` (model card) and ``eval.json``.

    Args:
        config: The run.
        train: ``(frame, mask)`` pairs to learn from.
        out_dir: Output folder.
        val: Held-out pairs scored at the end (Dice, clDice, at frame resolution).
        progress: Show tqdm bars.
        data_note: Where the frames came from, for the model card.

    Returns:
        Summary: paths, ``train_loss_before`` / ``train_loss_after`` (whole training images),
        loss history, seconds, and the held-out ``seg_dice``, ``seg_cldice``... when ``val``.

    Raises:
        ValueError: No training frames, or the checkpoint in ``out_dir`` is of another run.
    """
    if not train:
        raise ValueError("no training frames")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model, width, source = _initial_model(config)
    pairs = [to_working(f, m, width) for f, m in train]
    images = [p[0] for p in pairs]
    targets = [p[1] for p in pairs if p[1] is not None]
    user = PatchSampler(images, targets, config.patch)
    sim = None
    if config.mix_sim > 0:
        sim_images, sim_targets = _sim_working(config, width, out, progress)
        sim = PatchSampler(sim_images, sim_targets, config.patch)
    sampler = MixedSampler(user, sim, config.mix_sim)

    schedule = FitSchedule.of(config, learning_rate=config.lr, rng_salt=(7,))
    ckpt_path = out / "checkpoint.pt"
    run = {"config": config.to_dict(), "data": data_fingerprint(train)}
    result = fit(
        model,
        sampler,
        schedule,
        ckpt_path,
        run,
        extra={"loss_before": image_loss(model, images, targets)},
        steps=train_iterations,  # looked up here, so that a test can stand in for it
        differs="settings or frames differ",
        desc="fine-tune FR-UNet",
        progress=progress,
    )
    history, seconds, total = result.history, result.seconds, schedule.total
    loss_before = result.extra["loss_before"]
    loss_after = image_loss(model, images, targets)
    meta = {
        "init": source,
        "finetune_config": config.to_dict(),
        "data": data_note,
        "n_train": len(train),
        "n_val": len(val),
        "train_seconds": round(seconds, 1),
        "train_loss_before": loss_before,
        "train_loss_after": loss_after,
    }
    weights = save_weights(model, out / "frunet.pt", width, meta)
    summary: dict = {
        "weights": str(weights),
        "checkpoint": str(ckpt_path),
        "init": source,
        "iterations": total,
        "n_train": len(train),
        "n_val": len(val),
        "train_loss_before": loss_before,
        "train_loss_after": loss_after,
        "loss_history": history,
        "train_seconds": meta["train_seconds"],
    }
    metrics: dict[str, float] = {}
    if val:
        from kvd.perception.segmentation.infer import VesselSegmenter, evaluate_segmentation

        metrics = evaluate_segmentation(VesselSegmenter(weights), frames=val, progress=progress)
        summary.update(metrics)
        meta["eval"] = metrics
        save_weights(model, weights, width, meta)
    write_text(out / "eval.json", json.dumps(summary, indent=2) + "\n")
    _card(out / "frunet.md", weights, config, summary, width, data_note, metrics)
    return summary


def _card(
    path: Path,
    weights: Path,
    config: SegFinetuneConfig,
    summary: dict,
    width: int,
    data_note: str,
    metrics: dict[str, float],
) -> None:
    from kvd.perception.model_card import command_line, write_model_card

    init = summary["init"]
    started = (
        "a new network (random initialisation)"
        if init == "scratch"
        else f"`{init}` (its architecture and working width {width} px kept)"
    )
    mix = (
        f"; {config.mix_sim:.0%} of the patches from {config.sim_images} simulated frames of "
        "random phantoms (training appearance randomization)"
        if config.mix_sim > 0
        else ""
    )
    write_model_card(
        path,
        "FR-UNet vessel segmentation fine-tuned on labelled frames",
        weights,
        {
            "Started from": started,
            "Data": f"{summary['n_train']} labelled frames for training, {summary['n_val']} "
            f"held out{mix}. {data_note}",
            "Training": f"{summary['iterations']} Adam steps (lr {config.lr:g}, cosine decay), "
            f"batch {config.batch_size} patches of {config.patch.patch_px} working px, BCE + soft "
            f"Dice; {summary['train_seconds']:.0f} s. Whole-image loss on the training frames "
            f"{summary['train_loss_before']:.4f} before, {summary['train_loss_after']:.4f} after.",
            "Command": f"`{command_line()}`",
            "Use": "`kvd run --seg-weights THIS_FILE` (also `kvd demo`, `seg_weights:` in bench.yaml)",
            "Held-out evaluation": "Dice and clDice at frame resolution, DTI + largest component"
            if metrics
            else "none (no held-out frames: --val-fraction 0)",
        },
        {k: v for k, v in metrics.items() if k != "n_frames"} or None,
    )
