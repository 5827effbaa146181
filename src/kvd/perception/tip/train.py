"""Training (ultralytics, offline, from yolov8n.yaml) and evaluation of tip detectors."""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from kvd.atomic import write_bytes
from kvd.perception.tip.base import SHEATH_RADIUS_MM, TipDetector
from kvd.perception.tip.dataset import FrameSample
from kvd.perception.tip.tracker import TipTracker
from kvd.perception.trust import check_trusted, register_trusted


@dataclass(frozen=True)
class TrainConfig:
    """ultralytics training settings for the tip model (CPU-sized defaults).

    Attributes:
        epochs: Training epochs, >= 1.
        imgsz: Network input side, px (the crop size), multiple of 32.
        batch: Batch size, >= 1. Also used as ultralytics' nominal batch ``nbs``, so every
            batch is an optimizer step (the default nbs=64 accumulates 4 batches of 16: too
            few steps for a short CPU run).
        seed: Training seed.
        model_cfg: ultralytics model yaml (built from scratch: nothing is downloaded).
        close_mosaic: Final epochs without mosaic augmentation, >= 0.
        patience: Early-stopping patience in epochs, >= 1.
        warmup_epochs: Learning-rate warm-up, epochs (ultralytics' 3 would eat a short CPU run).
        time_h: Wall-time budget in hours; when set, ultralytics re-plans the epoch count after
            the first epoch so the whole schedule (and mosaic closing) fits the budget.
        device: torch device.
    """

    epochs: int = 20
    imgsz: int = 192
    batch: int = 16
    seed: int = 0
    model_cfg: str = "yolov8n.yaml"
    close_mosaic: int = 2
    patience: int = 100
    warmup_epochs: float = 0.5
    time_h: float | None = None
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"TrainConfig.epochs must be >= 1, got {self.epochs}")
        if self.imgsz < 32 or self.imgsz % 32:
            raise ValueError(f"TrainConfig.imgsz must be a multiple of 32 >= 32, got {self.imgsz}")
        if self.batch < 1:
            raise ValueError(f"TrainConfig.batch must be >= 1, got {self.batch}")
        if self.close_mosaic < 0:
            raise ValueError(f"TrainConfig.close_mosaic must be >= 0, got {self.close_mosaic}")
        if self.patience < 1:
            raise ValueError(f"TrainConfig.patience must be >= 1, got {self.patience}")
        if self.warmup_epochs < 0:
            raise ValueError(f"TrainConfig.warmup_epochs must be >= 0, got {self.warmup_epochs}")
        if self.time_h is not None and not 0 < self.time_h <= 100:
            raise ValueError(f"TrainConfig.time_h must be None or in (0, 100], got {self.time_h}")


def train_tip_model(
    data_yaml: str | Path,
    out_dir: str | Path,
    config: TrainConfig = TrainConfig(),
    init_weights: str | Path | None = None,
    resume: bool = False,
    keep: str = "best",
    validate: bool = True,
    run_name: str = "run",
) -> Path:
    """Train a YOLOv8 tip model offline on a dataset from :func:`write_yolo_dataset`.

    Args:
        data_yaml: The dataset.
        out_dir: Output folder (ultralytics' run goes to ``out_dir/run``).
        config: Training settings.
        init_weights: Start from these weights (fine-tuning, e.g. the shipped
            ``tip_yolov8n.pt``); None builds ``config.model_cfg`` from scratch.
        keep: ``"best"`` (ultralytics' best validation fitness) or ``"last"`` (the final
            epoch: nothing chosen on the validation crops, so they stay held out).
        validate: Validate after every epoch (False: after the last one only, which saves
            time when the validation crops are the training crops).
        run_name: ultralytics' run folder under ``out_dir``.
        resume: Continue the interrupted run in ``out_dir/run`` from its ``last.pt``
            (ultralytics keeps the epoch, optimizer and settings there).

    Returns:
        Path of the best weights, copied to ``out_dir/tip_yolov8n.pt``.
    """
    from kvd.perception.tip.yolo import import_ultralytics_offline

    if keep not in ("best", "last"):
        raise ValueError(f"keep must be 'best' or 'last', got {keep!r}")
    ultralytics = import_ultralytics_offline()
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    last = out / run_name / "weights" / "last.pt"
    if resume and last.is_file():
        ultralytics.YOLO(str(last), task="detect").train(resume=True)
        return _copy_best(out, keep, run_name)
    if init_weights is not None:
        check_trusted(init_weights, "starting YOLOv8 weights")  # ultralytics unpickles them
    model = ultralytics.YOLO(str(init_weights or config.model_cfg), task="detect")
    model.train(
        data=str(Path(data_yaml).resolve()),
        epochs=config.epochs,
        imgsz=config.imgsz,
        batch=config.batch,
        seed=config.seed,
        deterministic=True,
        device=config.device,
        workers=0,
        amp=False,  # the AMP check downloads a model
        plots=False,  # plots want fonts and cost time
        close_mosaic=config.close_mosaic,
        patience=config.patience,
        warmup_epochs=config.warmup_epochs,
        nbs=config.batch,
        val=validate,
        **({} if config.time_h is None else {"time": config.time_h}),
        project=str(out),
        name=run_name,
        exist_ok=True,
        pretrained=init_weights is not None,
        flipud=0.5,  # the wire can point any way: vertical flips are as valid as horizontal
        verbose=False,
    )
    return _copy_best(out, keep, run_name)


def _copy_best(out: Path, keep: str = "best", run_name: str = "run") -> Path:
    run = out / run_name / "weights"
    best = run / "best.pt" if keep == "best" and (run / "best.pt").exists() else run / "last.pt"
    final = out / "tip_yolov8n.pt"
    write_bytes(final, best.read_bytes())  # atomic: a killed copy leaves no half file
    register_trusted(final)  # written by this machine's kvd: loads without --trust-pickle
    return final


def evaluate_tip_detector(
    detector: TipDetector,
    episodes: Iterable[list[FrameSample]],
    *,
    use_tracker: bool = True,
    max_missed: int = 2,
    total: int | None = None,
    miss_px: float | None = None,
) -> dict[str, float]:
    """Tip error over recorded episodes (frame sequences with ground truth).

    Each episode runs through a fresh :class:`TipTracker` (or the bare detector with no hint
    when ``use_tracker`` is False). A frame counts as missed when nothing is returned, when
    the tracker only held its last position, or when the error exceeds ``miss_px`` (default:
    1 mm at the frame's scale); errors are over the frames that were not missed. A frame's
    ``sheath_px`` goes to the detector (``SHEATH_RADIUS_MM`` at the frame's scale).

    Returns:
        ``tip_median_px``, ``tip_p95_px``, ``tip_mean_px``, ``tip_median_mm``, ``tip_p95_mm``,
        ``tip_miss_rate``, ``tip_ms`` (median detection time per frame), ``n_frames``.
    """
    err_px: list[float] = []
    err_mm: list[float] = []
    times: list[float] = []
    n = missed = 0
    tracker = TipTracker(detector, max_missed=max_missed)
    for episode in tqdm(episodes, total=total, desc="eval tip", unit="episode"):
        tracker.reset()
        for s in episode:
            if s.sheath_px is not None or getattr(detector, "sheath_px", None) is not None:
                detector.set_sheath(s.sheath_px, SHEATH_RADIUS_MM / s.mm_per_px)
            t0 = time.perf_counter()
            det = tracker.update(s.frame) if use_tracker else detector.detect(s.frame)
            times.append(1e3 * (time.perf_counter() - t0))
            n += 1
            limit = miss_px if miss_px is not None else 1.0 / s.mm_per_px
            e = None if det is None else float(np.hypot(*(det.tip_px - s.tip_px)))
            if det is None or det.held or e is None or e > limit:
                missed += 1
                continue
            err_px.append(e)
            err_mm.append(e * s.mm_per_px)
    if n == 0:
        raise ValueError("evaluate_tip_detector got no frames")
    ep, em = np.asarray(err_px), np.asarray(err_mm)
    nan = float("nan")
    return {
        "tip_median_px": float(np.median(ep)) if len(ep) else nan,
        "tip_p95_px": float(np.percentile(ep, 95)) if len(ep) else nan,
        "tip_mean_px": float(np.mean(ep)) if len(ep) else nan,
        "tip_median_mm": float(np.median(em)) if len(em) else nan,
        "tip_p95_mm": float(np.percentile(em, 95)) if len(em) else nan,
        "tip_miss_rate": missed / n,
        "tip_ms": float(np.median(times)),
        "n_frames": float(n),
    }
