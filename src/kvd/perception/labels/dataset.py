"""Labelled frame folders: find the format, read the labels, validate them file by file.

A labelled set is a folder of images plus labels in one of the formats of
:mod:`kvd.perception.labels.formats`, matched to the images by file stem. The loaders return
the usable items *and* a list of :class:`LabelIssue` (missing image, empty mask, box outside
the frame, wrong class, size mismatch, unreadable file, ...), so a user sees every problem of
every file at once instead of the first exception.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kvd.perception.labels.formats import (
    TIP_NAMES,
    VESSEL_NAMES,
    ImageLabels,
    LabelFormatError,
    read_coco,
    read_cvat,
    read_labelme,
    read_png_mask,
    read_yolo,
    shapes_to_mask,
)

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp", ".jpg", ".jpeg", ".pgm")
MASK_FORMATS = ("png", "coco", "labelme", "cvat")
TIP_FORMATS = ("yolo", "coco", "labelme", "cvat")
#: Box corners may lie this far outside the frame (rounding in exports) before it is an error.
OUTSIDE_TOLERANCE_PX = 0.5


@dataclass(frozen=True)
class LabelIssue:
    """One problem of one label file.

    Attributes:
        file: The label file (or file#entry) the problem is in.
        problem: Short code: ``missing-image``, ``empty-mask``, ``box-outside``,
            ``wrong-class``, ``size-mismatch``, ``unreadable``, ``several-tips``,
            ``no-label``, ``no-tip``, ``bad-box``.
        detail: What exactly, in words.
        severity: ``"error"`` (the file cannot be used) or ``"warning"`` (skipped or doubtful).
    """

    file: str
    problem: str
    detail: str
    severity: str = "error"

    def __str__(self) -> str:
        return f"{self.severity}: {self.file}: {self.problem}: {self.detail}"


@dataclass
class SegItem:
    """One image with its vessel mask (bool (H, W), the image's size)."""

    image_path: Path
    mask: np.ndarray


@dataclass
class TipItem:
    """One image with its tip: position (corner-origin px) and the box it came from, if any."""

    image_path: Path
    tip_px: np.ndarray
    box_px: np.ndarray | None = None


@dataclass
class LabelReport:
    """What a loader found: usable items and every issue."""

    items: list = field(default_factory=list)
    issues: list[LabelIssue] = field(default_factory=list)
    format: str = ""

    @property
    def errors(self) -> list[LabelIssue]:
        """The issues of severity ``error``."""
        return [i for i in self.issues if i.severity == "error"]

    def summary(self) -> str:
        """One line: items, errors, warnings and the format."""
        n_err = len(self.errors)
        return (
            f"{len(self.items)} labelled frames ({self.format}), {n_err} error(s), "
            f"{len(self.issues) - n_err} warning(s)"
        )

    def raise_if_errors(self, what: str = "labels") -> None:
        """Raise :class:`LabelError` listing every error (for the command line)."""
        if self.errors:
            raise LabelError(
                f"{what}: {len(self.errors)} file(s) with errors:\n"
                + "\n".join(f"  {e}" for e in self.errors)
            )


class LabelError(ValueError):
    """Labels that cannot be used as they are (the message lists every error)."""


# ---------------------------------------------------------------------------- images


def list_images(images_dir: str | Path) -> dict[str, Path]:
    """Image files of a folder by stem (sorted by name).

    Raises:
        FileNotFoundError: The folder does not exist or holds no images.
    """
    folder = Path(images_dir)
    if not folder.is_dir():
        raise FileNotFoundError(f"image folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"image folder {folder} holds no {IMAGE_SUFFIXES} images")
    return {p.stem: p for p in files}


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file header (no full decode)."""
    from PIL import Image

    with Image.open(path) as im:
        return int(im.size[0]), int(im.size[1])


def read_mono(path: Path) -> np.ndarray:
    """An image file as mono uint8 (H, W), as the camera delivers frames."""
    import cv2

    from kvd.hardware.camera import to_mono8

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise OSError(f"cannot read image {path}")
    return to_mono8(img)


def _single(source: Path, suffix: str) -> bool:
    return source.is_file() and source.suffix.lower() == suffix


def detect_format(source: str | Path, kind: str) -> str:
    """The label format of ``source`` for ``kind`` ``"mask"`` or ``"tip"``: a ``.json`` file is
    COCO, an ``.xml`` file CVAT; a folder of ``.json`` is LabelMe, of ``.txt`` YOLO, of
    images PNG masks.

    Raises:
        FileNotFoundError: ``source`` does not exist.
        ValueError: Nothing recognisable in it.
    """
    src = Path(source)
    if not src.exists():
        raise FileNotFoundError(f"label source {src} does not exist")
    if _single(src, ".json"):
        return "coco"
    if _single(src, ".xml"):
        return "cvat"
    if src.is_dir():
        suffixes = {p.suffix.lower() for p in src.iterdir() if p.is_file()}
        if ".json" in suffixes:
            return "labelme"
        if kind == "tip" and ".txt" in suffixes:
            return "yolo"
        if kind == "mask" and suffixes & set(IMAGE_SUFFIXES):
            return "png"
    allowed = MASK_FORMATS if kind == "mask" else TIP_FORMATS
    raise ValueError(
        f"cannot tell the label format of {src}: expected a COCO .json, a CVAT .xml or a folder "
        f"of {'PNG masks' if kind == 'mask' else 'YOLO .txt'} / LabelMe .json files "
        f"(formats: {', '.join(allowed)})"
    )


def _entries(source: Path, fmt: str, images: dict[str, Path]) -> tuple[list, list[LabelIssue]]:
    """Label entries of a structured format (COCO, CVAT, LabelMe, YOLO), and read errors."""
    issues: list[LabelIssue] = []
    if fmt == "coco":
        return read_coco(source), issues
    if fmt == "cvat":
        return read_cvat(source), issues
    entries: list[ImageLabels] = []
    pattern = "*.json" if fmt == "labelme" else "*.txt"
    for f in sorted(source.glob(pattern)):
        if fmt == "yolo" and f.name == "classes.txt":
            continue
        try:
            if fmt == "labelme":
                entries.append(read_labelme(f))
            else:
                if f.stem not in images:
                    issues.append(LabelIssue(str(f), "missing-image", f"no image {f.stem}.*"))
                    continue
                entries.append(read_yolo(f, image_size(images[f.stem])))
        except (LabelFormatError, OSError) as exc:
            issues.append(LabelIssue(str(f), "unreadable", str(exc)))
    return entries, issues


def _match(
    entry: ImageLabels, images: dict[str, Path], issues: list[LabelIssue]
) -> tuple[Path, tuple[int, int]] | None:
    stem = Path(entry.image).stem
    if stem not in images:
        issues.append(
            LabelIssue(entry.source, "missing-image", f"image {entry.image!r} is not in the folder")
        )
        return None
    path = images[stem]
    size = image_size(path)
    if entry.size is not None and tuple(entry.size) != size:
        issues.append(
            LabelIssue(
                entry.source,
                "size-mismatch",
                f"labels are for {entry.size[0]}x{entry.size[1]} px, {path.name} is "
                f"{size[0]}x{size[1]} px",
            )
        )
        return None
    return path, size


def _unlabelled(images: dict[str, Path], used: set[str], issues: list[LabelIssue]) -> None:
    for stem, path in images.items():
        if stem not in used:
            issues.append(LabelIssue(str(path), "no-label", "no label for this image", "warning"))


# ---------------------------------------------------------------------------- masks


def load_masks(
    images_dir: str | Path,
    source: str | Path,
    fmt: str | None = None,
    names: tuple[str, ...] = VESSEL_NAMES,
) -> LabelReport:
    """Vessel masks of a labelled folder, validated.

    Args:
        images_dir: The frames.
        source: PNG mask folder, COCO ``.json``, LabelMe folder or CVAT ``.xml``.
        fmt: One of :data:`MASK_FORMATS`; None detects it (:func:`detect_format`).
        names: Class names read as vessel; other polygon/mask classes are ``wrong-class``.

    Returns:
        The report: :class:`SegItem` per usable image, and the issues.
    """
    images = list_images(images_dir)
    src = Path(source)
    fmt = fmt or detect_format(src, "mask")
    if fmt not in MASK_FORMATS:
        raise ValueError(f"mask format must be one of {MASK_FORMATS}, got {fmt!r}")
    report = LabelReport(format=fmt)
    used: set[str] = set()
    wanted = {n.lower() for n in names}
    if fmt == "png":
        for f in sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
            stem = f.stem[: -len(".mask")] if f.stem.endswith(".mask") else f.stem
            if stem not in images:
                report.issues.append(LabelIssue(str(f), "missing-image", f"no image {stem}.*"))
                continue
            used.add(stem)
            try:
                mask = read_png_mask(f)
            except LabelFormatError as exc:
                report.issues.append(LabelIssue(str(f), "unreadable", str(exc)))
                continue
            size = image_size(images[stem])
            if mask.shape != (size[1], size[0]):
                report.issues.append(
                    LabelIssue(
                        str(f),
                        "size-mismatch",
                        f"mask is {mask.shape[1]}x{mask.shape[0]} px, image {size[0]}x{size[1]}",
                    )
                )
                continue
            _add_mask(report, str(f), images[stem], mask)
        _unlabelled(images, used, report.issues)
        return report
    try:
        entries, read_issues = _entries(src, fmt, images)
    except LabelFormatError as exc:
        report.issues.append(LabelIssue(str(src), "unreadable", str(exc)))
        return report
    report.issues.extend(read_issues)
    for entry in entries:
        region = [s for s in entry.shapes if s.kind in ("polygon", "mask")]
        if not region:
            continue  # a tip-only entry (COCO / CVAT files may carry both)
        matched = _match(entry, images, report.issues)
        if matched is None:
            continue
        path, size = matched
        used.add(path.stem)
        other = sorted({s.label for s in region if s.label.lower() not in wanted})
        if other:
            report.issues.append(
                LabelIssue(
                    entry.source,
                    "wrong-class",
                    f"region class(es) {other}; vessel classes are {list(names)}",
                )
            )
            continue
        _add_mask(report, entry.source, path, shapes_to_mask(region, size, names))
    _unlabelled(images, used, report.issues)
    return report


def _add_mask(report: LabelReport, where: str, image: Path, mask: np.ndarray) -> None:
    if not mask.any():
        report.issues.append(LabelIssue(where, "empty-mask", "the mask has no vessel pixel"))
        return
    report.items.append(SegItem(image, mask))


# ---------------------------------------------------------------------------- tips


def load_tips(
    images_dir: str | Path,
    source: str | Path,
    fmt: str | None = None,
    names: tuple[str, ...] = TIP_NAMES,
) -> LabelReport:
    """Tip labels of a labelled folder, validated: one box or point per image.

    The tip is the box centre (the paper drew boxes around the tip) or the point. YOLO class
    ids other than 0 and other class names are ``wrong-class``; a box reaching outside the
    frame is ``box-outside``; two or more tips in one image are ``several-tips``.

    Args:
        images_dir: The frames.
        source: YOLO ``.txt`` folder, COCO ``.json``, LabelMe folder or CVAT ``.xml``.
        fmt: One of :data:`TIP_FORMATS`; None detects it.
        names: Class names read as the tip (YOLO: class 0).

    Returns:
        The report: :class:`TipItem` per usable image, and the issues.
    """
    images = list_images(images_dir)
    src = Path(source)
    fmt = fmt or detect_format(src, "tip")
    if fmt not in TIP_FORMATS:
        raise ValueError(f"tip format must be one of {TIP_FORMATS}, got {fmt!r}")
    report = LabelReport(format=fmt)
    try:
        entries, read_issues = _entries(src, fmt, images)
    except LabelFormatError as exc:
        report.issues.append(LabelIssue(str(src), "unreadable", str(exc)))
        return report
    report.issues.extend(read_issues)
    used: set[str] = set()
    wanted = {n.lower() for n in names}
    for entry in entries:
        marks = [s for s in entry.shapes if s.kind in ("box", "point")]
        if not marks and fmt != "yolo":
            continue  # a mask-only entry
        matched = _match(entry, images, report.issues)
        if matched is None:
            continue
        path, (w, h) = matched
        used.add(path.stem)
        if not marks:
            report.issues.append(
                LabelIssue(entry.source, "no-tip", "no tip box: frame skipped", "warning")
            )
            continue
        ok_class = (
            (lambda s: s.label == "0") if fmt == "yolo" else (lambda s: s.label.lower() in wanted)
        )
        wrong = sorted({s.label for s in marks if not ok_class(s)})
        if wrong:
            allowed = "class id 0" if fmt == "yolo" else f"classes {list(names)}"
            report.issues.append(
                LabelIssue(entry.source, "wrong-class", f"class(es) {wrong}; the tip is {allowed}")
            )
            continue
        if len(marks) > 1:
            report.issues.append(
                LabelIssue(entry.source, "several-tips", f"{len(marks)} tips; one per frame")
            )
            continue
        mark = marks[0]
        pts = np.asarray(mark.points, np.float64)
        if not np.all(np.isfinite(pts)):
            report.issues.append(LabelIssue(entry.source, "bad-box", "non-finite coordinates"))
            continue
        tol = OUTSIDE_TOLERANCE_PX
        if pts.min() < -tol or np.any(pts.max(axis=0) > np.array([w, h]) + tol):
            report.issues.append(
                LabelIssue(
                    entry.source,
                    "box-outside",
                    f"{mark.kind} {np.round(pts.ravel(), 1).tolist()} reaches outside the "
                    f"{w}x{h} px frame",
                )
            )
            continue
        if mark.kind == "box":
            if np.any(pts[1] - pts[0] <= 0):
                report.issues.append(
                    LabelIssue(
                        entry.source, "bad-box", f"box of zero or negative size {pts.ravel()}"
                    )
                )
                continue
            report.items.append(TipItem(path, pts.mean(axis=0), pts))
        else:
            report.items.append(TipItem(path, pts[0]))
    _unlabelled(images, used, report.issues)
    return report


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """A seeded split of ``n`` frames into (train, held-out) indices; at least one of each
    when ``val_fraction`` > 0 and ``n`` >= 2, none held out otherwise."""
    if n < 1:
        raise ValueError("need at least one labelled frame")
    if val_fraction <= 0 or n < 2:
        return list(range(n)), []
    n_val = min(n - 1, max(1, round(n * val_fraction)))
    order = np.random.default_rng([seed, 31]).permutation(n)
    return sorted(order[n_val:].tolist()), sorted(order[:n_val].tolist())


# ---------------------------------------------------------------------------- scale


def folder_mm_per_px(images_dir: str | Path, override: float | None = None) -> float | None:
    """The frames' scale: ``override`` when given, else the calibration in the folder's
    ``manifest.json`` (written by ``kvd bench record``), else None."""
    if override is not None:
        if not override > 0:
            raise ValueError(f"mm_per_px must be > 0, got {override}")
        return float(override)
    manifest = Path(images_dir) / "manifest.json"
    if manifest.is_file():
        try:
            cal = json.loads(manifest.read_text(encoding="utf-8")).get("calibration") or {}
            value = cal.get("mm_per_px")
            return float(value) if value else None
        except (ValueError, AttributeError):
            return None
    return None
