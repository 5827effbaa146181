"""Which perception weights a command uses: ``--seg-weights`` / ``--tip-weights``, then the
bench config's ``seg_weights`` / ``tip_weights``, then the shipped files.

One helper for every command that runs the pipeline (``kvd run``, ``kvd demo``,
``kvd console``), so they agree on the options, the precedence and the error messages.
Import-light: no torch or ultralytics until the models are built.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MODELS_DIR = Path(__file__).resolve().parents[1] / "assets" / "models"
SHIPPED_SEG_WEIGHTS = MODELS_DIR / "frunet.pt"
SHIPPED_TIP_WEIGHTS = MODELS_DIR / "tip_yolov8n.pt"


def add_weight_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--seg-weights`` and ``--tip-weights`` (default None: bench config, then shipped)."""
    parser.add_argument(
        "--seg-weights",
        type=Path,
        default=None,
        help="FR-UNet weights, e.g. from `kvd perception train-seg` (default: bench.yaml's "
        "seg_weights, else the shipped frunet.pt)",
    )
    parser.add_argument(
        "--tip-weights",
        type=Path,
        default=None,
        help="YOLOv8 tip weights, e.g. from `kvd perception train-tip` (default: bench.yaml's "
        "tip_weights, else the shipped tip_yolov8n.pt)",
    )


@dataclass(frozen=True)
class PerceptionWeights:
    """The weight files a run uses, and where each choice came from.

    Attributes:
        seg: FR-UNet weights file.
        tip: YOLOv8 weights file.
        seg_source: ``"option"``, ``"bench config"`` or ``"shipped"``.
        tip_source: The same for the tip weights.
    """

    seg: Path
    tip: Path
    seg_source: str = "shipped"
    tip_source: str = "shipped"

    def describe(self) -> str:
        """One line for the command's log."""
        return f"perception: FR-UNet {self.seg} ({self.seg_source}), YOLOv8 {self.tip} ({self.tip_source})"


def resolve_weights(
    seg: str | Path | None = None,
    tip: str | Path | None = None,
    bench_config: Any = None,
    *,
    check: bool = True,
) -> PerceptionWeights:
    """The weights to use: explicit paths first, then ``bench_config.seg_weights`` /
    ``tip_weights``, then the shipped files.

    Args:
        seg: ``--seg-weights`` (None: not given).
        tip: ``--tip-weights``.
        bench_config: A :class:`kvd.hardware.config.BenchConfig`, or None.
        check: Raise when a chosen file does not exist.

    Raises:
        FileNotFoundError: A chosen file is missing (the message names the option or key).
    """
    chosen = {}
    for kind, given, shipped in (
        ("seg", seg, SHIPPED_SEG_WEIGHTS),
        ("tip", tip, SHIPPED_TIP_WEIGHTS),
    ):
        from_config = getattr(bench_config, f"{kind}_weights", None)
        if given is not None:
            path, source, name = Path(given), "option", f"--{kind}-weights"
        elif from_config:
            path, source, name = Path(from_config), "bench config", f"{kind}_weights in bench.yaml"
        else:
            path, source, name = shipped, "shipped", "shipped file (reinstall kvd)"
        if check and not path.is_file():
            raise FileNotFoundError(f"{name}: no such weights file {path}")
        chosen[kind] = (path, source)
    return PerceptionWeights(chosen["seg"][0], chosen["tip"][0], chosen["seg"][1], chosen["tip"][1])


def build_perception(weights: PerceptionWeights) -> tuple[Any, Any]:
    """The segmenter and tip detector of ``weights``: ``(VesselSegmenter, YoloTipDetector)``."""
    from kvd.perception.segmentation import VesselSegmenter
    from kvd.perception.tip import YoloTipDetector

    return VesselSegmenter(weights.seg), YoloTipDetector(weights.tip)
