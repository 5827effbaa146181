"""The YOLOv8 tip detector on a user's labelled frames: fine-tuning from the shipped (or any)
weights, held-out split, optional sim frames mixed in, resume, model card, evaluation."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from kvd.atomic import commit_temp_file, write_bytes, write_json, write_text
from kvd.perception.tip.dataset import (
    CLASS_NAMES,
    CropConfig,
    FrameSample,
    crop_window,
    make_crops,
    yolo_label,
)
from kvd.perception.trust import register_trusted

#: Phantom seeds of the sim frames ``--mix-sim`` adds (below the reserved 10000-99999).
MIX_SIM_PHANTOM_SEED0 = 6000


@dataclass(frozen=True)
class TipFinetuneConfig:
    """One tip-detector run on labelled frames.

    Attributes:
        init: ``"shipped"``, ``"scratch"`` (``yolov8n.yaml``) or a path to ultralytics weights.
        epochs: Training epochs.
        imgsz: Crop / network input side, px (the shipped detector's 192).
        batch: Batch size.
        crops_per_frame: Full-resolution and (as many) 4x-downscaled crops with the tip at a
            random place, per training frame (a few labelled frames give many crops).
        negatives_per_frame: Full-resolution crops away from the tip, per frame.
        box_mm: Side of the tip box for point labels (boxes keep their labelled size), mm.
        val_fraction: Share of the frames held out (ultralytics' validation and the final
            px error); 0: none.
        mix_sim: Share of the training frames that are simulated frames of random phantoms
            (training appearance randomization), in [0, 1).
        time_h: Wall-time budget (ultralytics re-plans the epochs to fit), or None.
        mining_epochs: Epochs of a second round on the first round's weights, with hard
            negatives added: the detector's own confident false detections on the training
            frames (typically the wire's proximal end, which a person's labels never mark
            and random negative crops rarely hit); 0 (default): one round only. Measured
            harmful as it stands (``benchmarks.adaptation``: held-out misses 36% with 12 + 5
            epochs against 6% with 15 epochs and no mining), so it is off by default.
        mining_candidates: Coarse candidates per frame checked for false detections.
        mining_crops: Negative crops per false detection (centred, then shifted at random
            by up to a quarter crop): one false detection is a few crops among hundreds.
        seed: Split, crops and training.
    """

    init: str = "shipped"
    epochs: int = 15
    imgsz: int = 192
    batch: int = 16
    crops_per_frame: int = 12
    negatives_per_frame: int = 4
    box_mm: float = 4.0
    val_fraction: float = 0.2
    mix_sim: float = 0.0
    time_h: float | None = None
    mining_epochs: int = 0
    mining_candidates: int = 5
    mining_crops: int = 6
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mining_epochs < 0:
            raise ValueError(
                f"TipFinetuneConfig.mining_epochs must be >= 0, got {self.mining_epochs}"
            )
        for name, lo in (
            ("epochs", 1),
            ("batch", 1),
            ("crops_per_frame", 1),
            ("mining_candidates", 1),
            ("mining_crops", 1),
        ):
            if getattr(self, name) < lo:
                raise ValueError(
                    f"TipFinetuneConfig.{name} must be >= {lo}, got {getattr(self, name)}"
                )
        if self.negatives_per_frame < 0:
            raise ValueError("TipFinetuneConfig.negatives_per_frame must be >= 0")
        if self.imgsz < 32 or self.imgsz % 32:
            raise ValueError(f"TipFinetuneConfig.imgsz must be a multiple of 32, got {self.imgsz}")
        if not self.box_mm > 0:
            raise ValueError(f"TipFinetuneConfig.box_mm must be > 0, got {self.box_mm}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(
                f"TipFinetuneConfig.val_fraction must be in [0, 1), got {self.val_fraction}"
            )
        if not 0 <= self.mix_sim < 1:
            raise ValueError(f"TipFinetuneConfig.mix_sim must be in [0, 1), got {self.mix_sim}")
        if self.time_h is not None and not 0 < self.time_h <= 100:
            raise ValueError(f"TipFinetuneConfig.time_h must be in (0, 100], got {self.time_h}")

    def to_dict(self) -> dict:
        """JSON-able dict (kept in ``finetune.json`` to refuse resuming another run)."""
        return asdict(self)


def init_weights_path(init: str) -> Path | None:
    """The weights a run starts from (None: from scratch)."""
    if init == "scratch":
        return None
    if init == "shipped":
        from kvd.perception.tip.yolo import DEFAULT_WEIGHTS

        return DEFAULT_WEIGHTS
    path = Path(init)
    if not path.is_file():
        raise FileNotFoundError(f"tip weights to start from not found: {path}")
    return path


def _negatives(
    sample: FrameSample, n: int, config: CropConfig, rng: np.random.Generator
) -> list[tuple[np.ndarray, None]]:
    # Crops whose window holds no part of the tip's box: anywhere on the frame (labelled
    # frames have no wire polyline to follow, unlike the sim's negatives).
    h, w = sample.frame.shape
    box = config.box_mm / sample.mm_per_px
    reach = config.crop_px / 2 + box
    out: list[tuple[np.ndarray, None]] = []
    for _ in range(50 * n):
        if len(out) == n:
            break
        c = rng.uniform([0, 0], [w, h])
        if np.max(np.abs(c - sample.tip_px)) > reach:
            out.append((crop_window(sample.frame, c, config.crop_px, 1)[0], None))
    return out


def write_labelled_dataset(
    out_dir: Path,
    train: Sequence[FrameSample],
    val: Sequence[FrameSample],
    config: TipFinetuneConfig,
    sim: Sequence[FrameSample] = (),
) -> Path:
    """An ultralytics dataset of crops of labelled (and sim) frames; returns ``data.yaml``."""
    rng = np.random.default_rng([config.seed, 11])
    counts = {"train": 0, "val": 0}
    for split in ("train", "val"):
        (out_dir / "images" / split).mkdir(parents=True, exist_ok=True)
        (out_dir / "labels" / split).mkdir(parents=True, exist_ok=True)
    jobs = [("train", s) for s in train] + [("val", s) for s in val] + [("train", s) for s in sim]
    for i, (split, s) in enumerate(tqdm(jobs, desc="tip crops", unit="frame")):
        labelled = len(s.wire_px) == 0  # a person's label: no wire polyline for negatives
        crop = CropConfig(
            crop_px=config.imgsz,
            box_mm=config.box_mm if s.box_px is None else s.box_px * s.mm_per_px,
            fine_per_frame=config.crops_per_frame,
            coarse_per_frame=config.crops_per_frame,
            negative_fraction=0.0 if labelled else 0.3,
        )
        items: list[tuple[np.ndarray, str]] = []
        for c in make_crops(s, crop, rng):
            text = "" if c.tip_px is None else yolo_label(c.tip_px, c.box_px, crop.crop_px) + "\n"
            items.append((c.image, text))
        if labelled:
            items += [(img, "") for img, _ in _negatives(s, config.negatives_per_frame, crop, rng)]
        for j, (img, text) in enumerate(items):
            stem = f"f{i:05d}_{j}"
            cv2.imwrite(str(out_dir / "images" / split / f"{stem}.png"), img)
            (out_dir / "labels" / split / f"{stem}.txt").write_text(text)
            counts[split] += 1
    val_dir = "images/val" if counts["val"] else "images/train"
    yaml_path = out_dir / "data.yaml"
    yaml_path.write_text(
        f"path: {out_dir.resolve()}\ntrain: images/train\nval: {val_dir}\n"
        "names:\n" + "".join(f"  {k}: {v}\n" for k, v in enumerate(CLASS_NAMES))
    )
    (out_dir / "manifest.json").write_text(
        json.dumps({"crops": counts, "frames": [s.source for _, s in jobs]}, indent=1)
    )
    return yaml_path


def mine_hard_negatives(
    weights: Path,
    samples: Sequence[FrameSample],
    out_dir: Path,
    config: TipFinetuneConfig,
) -> int:
    """Write crops of the detector's confident false detections on labelled frames as
    negatives into ``out_dir`` (``images/train``, ``labels/train``); returns how many.

    Each frame gets a whole-frame search (no tracker hint, as after a lost track); every
    candidate whose full-resolution check is still confident (>= the detector's threshold)
    and whose crop would not hold the labelled tip becomes ``config.mining_crops`` negative
    crops (centred, then shifted by up to a quarter crop). Hand-written: hard-negative mining is a training
    strategy ultralytics does not offer.
    """
    from kvd.perception.tip.yolo import YoloTipConfig, YoloTipDetector

    det = YoloTipDetector(weights, YoloTipConfig(candidates=config.mining_candidates))
    rng = np.random.default_rng([config.seed, 13])
    n = config.imgsz
    count = 0
    for i, s in enumerate(samples):
        if len(s.wire_px):  # sim frames have their wire-shaft negatives already
            continue
        box = config.box_mm / s.mm_per_px if s.box_px is None else s.box_px
        for box_px, _ in det._coarse(s.frame, None):
            c = 0.5 * (box_px[:2] + box_px[2:])
            if np.max(np.abs(c - s.tip_px)) <= n / 2 + box:  # the tip would be in the crop
                continue
            crop, _ = crop_window(s.frame, c, n, 1)
            if not det._predict(crop):
                continue  # the fine stage already rejects it
            shifts = [np.zeros(2), *rng.uniform(-n / 4, n / 4, (config.mining_crops - 1, 2))]
            for k, shift in enumerate(shifts):
                centre = c + np.asarray(shift)
                if np.max(np.abs(centre - s.tip_px)) <= n / 2 + box:
                    continue
                img, _ = crop_window(s.frame, centre, n, 1)
                stem = f"hard_{i:05d}_{count}_{k}"
                cv2.imwrite(str(out_dir / "images" / "train" / f"{stem}.png"), img)
                (out_dir / "labels" / "train" / f"{stem}.txt").write_text("")
            count += 1
    return count


def sim_samples(n: int, seed: int) -> list[FrameSample]:
    """``n`` sim frames of random phantoms (training appearance) for ``mix_sim``."""
    from kvd.perception.tip.dataset import SimDriveConfig, flatten, sim_episodes

    moves = 9
    phantoms = max(1, -(-n // (moves + 1)))
    seed0 = MIX_SIM_PHANTOM_SEED0 + 100 * seed
    drive = SimDriveConfig(
        phantom_seeds=tuple(range(seed0, seed0 + phantoms)),
        episodes_per_phantom=1,
        moves_per_episode=moves,
        seed=seed,
    )
    return list(flatten(sim_episodes(drive)))[:n]


def finetune_tip_detector(
    config: TipFinetuneConfig,
    train: Sequence[FrameSample],
    out_dir: str | Path,
    val: Sequence[FrameSample] = (),
    data_note: str = "",
) -> dict:
    """Fine-tune (or train) the YOLOv8 tip model on labelled frames, then score it.

    A run killed half-way continues from ``out_dir/run/weights/last.pt`` when started again
    with the same settings and frames. Writes ``tip_yolov8n.pt`` (the last epoch's weights,
    so nothing is chosen on the held-out frames), ``tip_yolov8n.md`` and ``eval.json``.

    Returns:
        Summary: paths, seconds, and on the held-out frames ``tip_median_px``,
        ``tip_p95_px``, ``tip_miss_rate``... (each frame detected without a tracker hint).

    Raises:
        ValueError: No frames, or ``out_dir`` holds another run.
    """
    from kvd.perception.tip.train import TrainConfig, evaluate_tip_detector, train_tip_model
    from kvd.perception.tip.yolo import YoloTipDetector

    if not train:
        raise ValueError("no training frames")
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    run_info = {
        "config": config.to_dict(),
        "frames": [s.source for s in train],
        "val": [s.source for s in val],
    }
    info_path = out / "finetune.json"
    last = out / "run" / "weights" / "last.pt"
    resume = False
    if info_path.exists():
        previous = json.loads(info_path.read_text())
        if previous.get("run") != run_info:
            raise ValueError(
                f"{out} holds another tip run (settings or frames differ); use another --out"
            )
        if (out / "eval.json").exists() and (out / "tip_yolov8n.pt").exists():
            print(f"{out} already holds this finished run: nothing to do")
            return json.loads((out / "eval.json").read_text())
        resume = last.is_file()
    write_json(info_path, {"run": run_info}, indent=1)
    t0 = time.perf_counter()
    init = init_weights_path(config.init)
    if resume:
        print(f"resuming the interrupted run from {last}")
        data_yaml = out / "dataset" / "data.yaml"
    else:
        sim: list[FrameSample] = []
        if config.mix_sim > 0:
            n_sim = max(1, round(config.mix_sim / (1 - config.mix_sim) * len(train)))
            sim = sim_samples(n_sim, config.seed)
        data_yaml = write_labelled_dataset(out / "dataset", train, val, config, sim)
    tc = TrainConfig(
        epochs=config.epochs,
        imgsz=config.imgsz,
        batch=config.batch,
        seed=config.seed,
        time_h=config.time_h,
        close_mosaic=min(2, config.epochs),
    )
    round1 = out / "round1.pt"
    if not round1.is_file():
        weights = train_tip_model(
            data_yaml, out, tc, init_weights=init, resume=resume, keep="last", validate=bool(val)
        )
        commit_temp_file(weights, round1)  # fsync, then rename: round1.pt is trusted on resume
        register_trusted(round1)
    weights, n_hard = round1, 0
    if config.mining_epochs > 0:
        last2 = out / "run2" / "weights" / "last.pt"
        if not last2.is_file():
            n_hard = mine_hard_negatives(round1, train, out / "dataset", config)
            print(f"hard negatives: {n_hard} false detections on the training frames")
            write_json(out / "hard_negatives.json", {"false_detections": n_hard}, indent=None)
        else:
            n_hard = json.loads((out / "hard_negatives.json").read_text())["false_detections"]
        if n_hard:
            tc2 = replace(
                tc, epochs=config.mining_epochs, close_mosaic=min(2, config.mining_epochs)
            )
            weights = train_tip_model(
                data_yaml,
                out,
                tc2,
                init_weights=round1,
                resume=last2.is_file(),
                keep="last",
                validate=bool(val),
                run_name="run2",
            )
    final = out / "tip_yolov8n.pt"
    if weights != final:
        write_bytes(final, weights.read_bytes())
        register_trusted(final)  # written by this machine's kvd
    weights = final
    seconds = time.perf_counter() - t0
    summary: dict = {
        "weights": str(weights),
        "init": "scratch" if init is None else str(init),
        "n_train": len(train),
        "n_val": len(val),
        "hard_negatives": n_hard,
        "train_seconds": round(seconds, 1),
    }
    metrics: dict[str, float] = {}
    if val:
        det = YoloTipDetector(weights)
        metrics = evaluate_tip_detector(det, [[s] for s in val], use_tracker=False, total=len(val))
        summary.update(metrics)
    write_text(out / "eval.json", json.dumps(summary, indent=2) + "\n")
    _card(out / "tip_yolov8n.md", weights, config, summary, data_note, metrics)
    return summary


def _card(
    path: Path,
    weights: Path,
    config: TipFinetuneConfig,
    summary: dict,
    data_note: str,
    metrics: dict[str, float],
) -> None:
    from kvd.perception.model_card import command_line, write_model_card

    mix = (
        f"; {config.mix_sim:.0%} of the training frames simulated (random phantoms, "
        "training appearance randomization)"
        if config.mix_sim > 0
        else ""
    )
    write_model_card(
        path,
        "YOLOv8n guidewire-tip detector fine-tuned on labelled frames (ultralytics, AGPL-3.0)",
        weights,
        {
            "Started from": "yolov8n.yaml (random initialisation)"
            if summary["init"] == "scratch"
            else f"`{summary['init']}`",
            "Data": f"{summary['n_train']} labelled frames for training, {summary['n_val']} "
            f"held out{mix}. Per frame {config.crops_per_frame} full-resolution and "
            f"{config.crops_per_frame} 4x-downscaled {config.imgsz} px crops with the tip, "
            f"{config.negatives_per_frame} without. {data_note}",
            "Training": f"ultralytics, offline, {config.epochs} epochs, batch {config.batch}, "
            f"imgsz {config.imgsz}; then {config.mining_epochs if summary['hard_negatives'] else 0} "
            f"epochs more with {summary['hard_negatives']} hard negatives (the first round's "
            f"false detections on the training frames, {config.mining_crops} crops each); the last epoch's weights "
            f"are kept (none chosen on the held-out frames); {summary['train_seconds']:.0f} s "
            "including the crops.",
            "Command": f"`{command_line()}`",
            "Use": "`kvd run --tip-weights THIS_FILE` (also `kvd demo`, `tip_weights:` in bench.yaml)",
            "Held-out evaluation": "each frame searched without a tracker hint; a miss is no "
            "detection or an error above 1 mm"
            if metrics
            else "none (no held-out frames)",
        },
        {k: v for k, v in metrics.items() if k != "n_frames"} or None,
    )


def labelled_samples(items: Sequence, mm_per_px: float) -> list[FrameSample]:
    """Frames of a labelled folder (:class:`kvd.perception.labels.TipItem`) as
    :class:`FrameSample` (read from disk; no wire polyline)."""
    from kvd.perception.labels import read_mono

    out = []
    for it in items:
        box = None
        if it.box_px is not None:
            box = float(np.mean(np.asarray(it.box_px)[1] - np.asarray(it.box_px)[0]))
        out.append(
            FrameSample(
                read_mono(it.image_path),
                np.asarray(it.tip_px, np.float64),
                np.zeros((0, 2)),
                float(mm_per_px),
                source=f"label:{it.image_path.name}",
                box_px=box,
            )
        )
    return out
