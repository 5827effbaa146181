"""Guidewire tip detection: interface, oracle, YOLOv8 detector (lazy), tracker, datasets."""

from kvd.perception.tip.base import SHEATH_RADIUS_MM, TipDetection, TipDetector
from kvd.perception.tip.dataset import (
    Crop,
    CropConfig,
    FrameSample,
    SyntheticConfig,
    crop_window,
    make_crops,
    parse_yolo_label,
    synthetic_frame,
    synthetic_frames,
    write_yolo_dataset,
    yolo_label,
)
from kvd.perception.tip.oracle import OracleTipDetector
from kvd.perception.tip.tracker import TipTracker, TrackerSmoothing

__all__ = [
    "SHEATH_RADIUS_MM",
    "Crop",
    "CropConfig",
    "FrameSample",
    "OracleTipDetector",
    "SyntheticConfig",
    "TipDetection",
    "TipDetector",
    "TipTracker",
    "TrackerSmoothing",
    "YoloTipDetector",
    "crop_window",
    "evaluate_tip_detector",
    "make_crops",
    "parse_yolo_label",
    "synthetic_frame",
    "synthetic_frames",
    "write_yolo_dataset",
    "yolo_label",
]


def __getattr__(name: str):
    # ultralytics/torch load only when the YOLO detector or training is used
    if name == "YoloTipDetector":
        from kvd.perception.tip.yolo import YoloTipDetector

        return YoloTipDetector
    if name == "evaluate_tip_detector":
        from kvd.perception.tip.train import evaluate_tip_detector

        return evaluate_tip_detector
    raise AttributeError(f"module 'kvd.perception.tip' has no attribute {name!r}")
