"""Readers and writers of the label formats annotation tools export: PNG masks, COCO, LabelMe,
CVAT XML (vessel masks) and YOLO ``.txt``, COCO boxes, LabelMe / CVAT points (tip).

Coordinates: kvd's pixel convention has its origin at the top-left pixel *corner* (pixel
(u, v) covers [u, u+1) x [v, v+1)); COCO, CVAT and YOLO use the same, LabelMe puts integer
coordinates at pixel *centres* (PIL's drawing convention) and is shifted by half a pixel on
the way in and out. Polygons are filled with OpenCV (``cv2.fillPoly`` at 1/16 px), which
needs no extra dependency; COCO run-length masks (``iscrowd``) need pycocotools when they are
compressed strings (``pip install 'kvd[labels]'``).

Every reader returns plain records and raises :class:`LabelFormatError` with the file name
when a file cannot be parsed; what is *wrong* with parsed labels (missing image, empty mask,
box outside the frame, wrong class) is the validator's job (:mod:`kvd.perception.labels.dataset`).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

#: Class names read as the vessel lumen and as the guidewire tip (case-insensitive).
VESSEL_NAMES = ("vessel", "vessels", "lumen")
TIP_NAMES = ("tip", "guidewire_tip", "guidewire tip", "wire_tip")
_PIP_COCO = "pip install 'kvd[labels]'  (or: pip install pycocotools)"
_SHIFT = 4  # sub-pixel bits for cv2.fillPoly


class LabelFormatError(ValueError):
    """A label file that cannot be read (bad JSON/XML/text); the message names the file."""


@dataclass
class Shape:
    """One annotated shape of one image, in kvd pixel coordinates (corner origin).

    Attributes:
        label: Class name as written in the file (YOLO: the class id as text).
        kind: ``"polygon"``, ``"mask"``, ``"box"`` or ``"point"``.
        points: (n, 2) polygon vertices; (2, 2) box corners (x0, y0), (x1, y1); (1, 2) point.
        mask: bool (H, W) for ``"mask"`` shapes (RLE / brush), else None.
    """

    label: str
    kind: str
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    mask: np.ndarray | None = None


@dataclass
class ImageLabels:
    """The shapes one label file (or one image entry of a COCO / CVAT file) gives an image.

    Attributes:
        image: The image's file name as the label file refers to it.
        source: The label file (and entry) it came from, for reports.
        shapes: Its shapes.
        size: (width, height) the label file states, or None.
    """

    image: str
    source: str
    shapes: list[Shape] = field(default_factory=list)
    size: tuple[int, int] | None = None


# ---------------------------------------------------------------------------- rasterizing


def fill_polygons(polygons: Iterable[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """Union of polygons (corner-origin px) as a bool (H, W) mask: a pixel is in when its
    centre is inside or on the outline."""
    mask = np.zeros(shape, np.uint8)
    pts = [
        np.round((np.asarray(p, np.float64) - 0.5) * (1 << _SHIFT)).astype(np.int32)
        for p in polygons
        if len(p) >= 3
    ]
    if pts:
        cv2.fillPoly(mask, pts, 1, cv2.LINE_8, _SHIFT)
    return mask.astype(bool)


def mask_polygons(mask: np.ndarray) -> tuple[list[np.ndarray], int]:
    """Outer outlines of a mask's components as polygons through boundary pixel centres
    (corner-origin px), which :func:`fill_polygons` fills back to the same pixels.

    Returns:
        ``(polygons, hole_px)``: hole pixels a polygon format cannot hold (lost on writing).
    """
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    contours, hierarchy = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    polys, hole_px = [], 0
    for i, c in enumerate(contours):
        if hierarchy is not None and hierarchy[0][i][3] >= 0:  # a hole
            hole_px += int(cv2.contourArea(c)) + 1
            continue
        pts = c.reshape(-1, 2).astype(np.float64) + 0.5
        if len(pts) < 3:  # a one- or two-pixel blob: a box just around its pixel centres
            (x0, y0), (x1, y1) = pts.min(axis=0) - 0.4, pts.max(axis=0) + 0.4
            pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        polys.append(pts)
    return polys, hole_px


def shapes_to_mask(
    shapes: Sequence[Shape], size: tuple[int, int], names: Sequence[str] = VESSEL_NAMES
) -> np.ndarray:
    """Union of the vessel-class polygons and masks of one image: bool (H, W); ``size`` is
    (width, height)."""
    w, h = size
    wanted = {n.lower() for n in names}
    polys = [s.points for s in shapes if s.kind == "polygon" and s.label.lower() in wanted]
    mask = fill_polygons(polys, (h, w))
    for s in shapes:
        if s.kind == "mask" and s.label.lower() in wanted and s.mask is not None:
            if s.mask.shape == mask.shape:
                mask |= s.mask
    return mask


# ---------------------------------------------------------------------------- PNG masks


def read_png_mask(path: str | Path) -> np.ndarray:
    """A mask image (any non-zero pixel is vessel; colour or 16-bit allowed) as bool (H, W)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise LabelFormatError(f"{path}: cannot read the mask image")
    if img.ndim == 3:
        img = img[..., :3].max(axis=2)
    return np.asarray(img) > 0


def write_png_mask(mask: np.ndarray, path: str | Path) -> Path:
    """Write a mask as an 8-bit PNG (vessel 255, background 0)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.asarray(mask, bool).astype(np.uint8) * 255):
        raise OSError(f"cannot write {path}")
    return path


# ---------------------------------------------------------------------------- YOLO


def read_yolo(path: str | Path, size: tuple[int, int]) -> ImageLabels:
    """A YOLO detection label file (``class cx cy w h``, normalised to the image size).

    Args:
        path: The ``.txt`` file (its stem names the image).
        size: (width, height) of the image, to turn the normalised boxes into px.
    """
    path = Path(path)
    w, h = size
    out = ImageLabels(image=path.stem, source=str(path), size=None)
    for k, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 5:
            raise LabelFormatError(
                f"{path}:{k}: expected 'class cx cy w h', got {len(parts)} values"
            )
        try:
            cls = int(float(parts[0]))
            cx, cy, bw, bh = (float(v) for v in parts[1:])
        except ValueError as exc:
            raise LabelFormatError(f"{path}:{k}: not numbers: {line!r}") from exc
        box = np.array([[cx - bw / 2, cy - bh / 2], [cx + bw / 2, cy + bh / 2]]) * [w, h]
        out.shapes.append(Shape(label=str(cls), kind="box", points=box))
    return out


def write_yolo(
    path: str | Path, boxes_px: Sequence[np.ndarray], size: tuple[int, int], class_id: int = 0
) -> Path:
    """Write boxes ((2, 2) corners, px) as a YOLO label file normalised to ``size``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    w, h = size
    lines = []
    for b in boxes_px:
        (x0, y0), (x1, y1) = np.asarray(b, np.float64)
        lines.append(
            f"{class_id} {(x0 + x1) / 2 / w:.6f} {(y0 + y1) / 2 / h:.6f} "
            f"{(x1 - x0) / w:.6f} {(y1 - y0) / h:.6f}"
        )
    path.write_text("".join(line + "\n" for line in lines), encoding="utf-8")
    return path


# ---------------------------------------------------------------------------- COCO


def _rle_to_mask(rle: dict, size: tuple[int, int], where: str) -> np.ndarray:
    w, h = size
    counts = rle.get("counts")
    if isinstance(counts, list):  # uncompressed RLE: column-major run lengths from 0
        flat = np.zeros(h * w, bool)
        pos, value = 0, False
        for n in counts:
            flat[pos : pos + int(n)] = value
            pos += int(n)
            value = not value
        return flat.reshape(w, h).T.copy()
    try:
        from pycocotools import mask as mask_utils
    except ModuleNotFoundError as exc:
        raise LabelFormatError(
            f"{where}: compressed COCO RLE masks need pycocotools: {_PIP_COCO}"
        ) from exc
    return np.asarray(mask_utils.decode(rle), bool)


def read_coco(path: str | Path) -> list[ImageLabels]:
    """A COCO instances file: polygons, RLE masks and boxes per image (``file_name``).

    Boxes come back as ``"box"`` shapes and segmentations as ``"polygon"`` / ``"mask"``
    shapes; the class is the category's name.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        images = {int(im["id"]): im for im in data["images"]}
        cats = {int(c["id"]): str(c["name"]) for c in data.get("categories", [])}
        anns = data.get("annotations", [])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise LabelFormatError(f"{path}: not a COCO annotation file ({exc})") from exc
    out = {
        i: ImageLabels(
            image=str(im["file_name"]),
            source=f"{path}#image_id={i}",
            size=(int(im["width"]), int(im["height"])) if "width" in im else None,
        )
        for i, im in images.items()
    }
    for a in anns:
        try:
            img = out[int(a["image_id"])]
        except (KeyError, ValueError):
            raise LabelFormatError(
                f"{path}: annotation {a.get('id')} refers to unknown image_id {a.get('image_id')}"
            ) from None
        label = cats.get(int(a.get("category_id", -1)), f"category {a.get('category_id')}")
        seg = a.get("segmentation")
        if isinstance(seg, list):
            for poly in seg:
                pts = np.asarray(poly, np.float64).reshape(-1, 2)
                img.shapes.append(Shape(label=label, kind="polygon", points=pts))
        elif isinstance(seg, dict):
            size = img.size or tuple(seg.get("size", (0, 0)))[::-1]
            where = f"{path} annotation {a.get('id')}"
            img.shapes.append(
                Shape(label=label, kind="mask", mask=_rle_to_mask(seg, size, where))  # type: ignore[arg-type]
            )
        elif a.get("bbox") is not None:
            x, y, bw, bh = (float(v) for v in a["bbox"])
            img.shapes.append(
                Shape(label=label, kind="box", points=np.array([[x, y], [x + bw, y + bh]]))
            )
    return list(out.values())


def write_coco(
    path: str | Path,
    images: Sequence[tuple[str, tuple[int, int]]],
    masks: dict[str, np.ndarray] | None = None,
    boxes: dict[str, Sequence[np.ndarray]] | None = None,
) -> Path:
    """Write a COCO instances file: vessel polygons (category ``vessel``) and tip boxes
    (category ``tip``).

    Args:
        path: The ``.json`` to write.
        images: ``(file name, (width, height))`` of each image.
        masks: Vessel mask per file name; polygons of its outer outlines (a mask with holes
            is written as uncompressed RLE instead, which keeps them).
        boxes: Tip boxes ((2, 2) corners, px) per file name.
    """
    masks, boxes = masks or {}, boxes or {}
    out: dict = {
        "images": [],
        "annotations": [],
        "categories": [{"id": 1, "name": "vessel"}, {"id": 2, "name": "tip"}],
    }
    aid = 1
    for iid, (name, (w, h)) in enumerate(images, 1):
        out["images"].append({"id": iid, "file_name": name, "width": int(w), "height": int(h)})
        if name in masks:
            m = np.asarray(masks[name], bool)
            polys, holes = mask_polygons(m)
            if holes:
                seg: object = {"size": [h, w], "counts": _uncompressed_rle(m)}
            else:
                seg = [[round(float(v), 2) for v in p.ravel()] for p in polys]
            ys, xs = np.nonzero(m)
            bbox = (
                [float(xs.min()), float(ys.min()), float(np.ptp(xs) + 1), float(np.ptp(ys) + 1)]
                if len(xs)
                else [0.0, 0.0, 0.0, 0.0]
            )
            out["annotations"].append(
                {
                    "id": aid,
                    "image_id": iid,
                    "category_id": 1,
                    "segmentation": seg,
                    "area": float(m.sum()),
                    "bbox": bbox,
                    "iscrowd": int(bool(holes)),
                }
            )
            aid += 1
        for b in boxes.get(name, []):
            (x0, y0), (x1, y1) = np.asarray(b, np.float64)
            out["annotations"].append(
                {
                    "id": aid,
                    "image_id": iid,
                    "category_id": 2,
                    "bbox": [x0, y0, x1 - x0, y1 - y0],
                    "area": (x1 - x0) * (y1 - y0),
                    "iscrowd": 0,
                }
            )
            aid += 1
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out), encoding="utf-8")
    return path


def _uncompressed_rle(mask: np.ndarray) -> list[int]:
    flat = np.asarray(mask, bool).T.ravel()  # column-major, as COCO
    change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    return ([0] + runs) if flat.size and flat[0] else runs


# ---------------------------------------------------------------------------- LabelMe


def read_labelme(path: str | Path) -> ImageLabels:
    """One LabelMe JSON: polygons (vessel), points and rectangles (tip)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        shapes = data["shapes"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise LabelFormatError(f"{path}: not a LabelMe file ({exc})") from exc
    size = None
    if "imageWidth" in data and "imageHeight" in data:
        size = (int(data["imageWidth"]), int(data["imageHeight"]))
    out = ImageLabels(
        image=Path(str(data.get("imagePath") or path.stem)).name, source=str(path), size=size
    )
    for s in shapes:
        # LabelMe: integer coordinates at pixel centres -> kvd corner origin: + 0.5
        pts = np.asarray(s.get("points", []), np.float64).reshape(-1, 2) + 0.5
        kind = {"polygon": "polygon", "rectangle": "box", "point": "point"}.get(
            str(s.get("shape_type", "polygon")), ""
        )
        if not kind:
            continue  # lines, circles ...: not used by kvd
        if kind == "box":
            pts = np.array([pts.min(axis=0), pts.max(axis=0)])
        out.shapes.append(Shape(label=str(s.get("label", "")), kind=kind, points=pts))
    return out


def write_labelme(
    path: str | Path,
    image_name: str,
    size: tuple[int, int],
    mask: np.ndarray | None = None,
    tip_px: np.ndarray | None = None,
) -> Path:
    """Write one LabelMe JSON: the mask's outer outlines as ``vessel`` polygons and the tip as
    a ``tip`` point."""
    shapes = []
    if mask is not None:
        for p in mask_polygons(mask)[0]:
            shapes.append(
                {
                    "label": "vessel",
                    "points": (p - 0.5).round(2).tolist(),
                    "shape_type": "polygon",
                    "group_id": None,
                    "flags": {},
                }
            )
    if tip_px is not None:
        pt = (np.asarray(tip_px, np.float64) - 0.5).round(3).tolist()
        shapes.append(
            {"label": "tip", "points": [pt], "shape_type": "point", "group_id": None, "flags": {}}
        )
    data: dict[str, object] = {
        "version": "5.4.1",
        "flags": {},
        "shapes": shapes,
        "imagePath": image_name,
        "imageData": None,
        "imageWidth": int(size[0]),
        "imageHeight": int(size[1]),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1), encoding="utf-8")
    return path


# ---------------------------------------------------------------------------- CVAT


def _cvat_points(text: str) -> np.ndarray:
    return np.array(
        [[float(v) for v in p.split(",")] for p in text.split(";") if p.strip()], np.float64
    ).reshape(-1, 2)


def _cvat_mask(el: ET.Element, size: tuple[int, int]) -> np.ndarray:
    # CVAT brush masks: run lengths (background first), row-major inside the box.
    w, h = size
    left, top = int(float(el.get("left", 0))), int(float(el.get("top", 0)))
    mw, mh = int(float(el.get("width", 0))), int(float(el.get("height", 0)))
    runs = [int(v) for v in str(el.get("rle", "")).split(",") if v.strip()]
    flat = np.zeros(mw * mh, bool)
    pos, value = 0, False
    for n in runs:
        flat[pos : pos + n] = value
        pos += n
        value = not value
    out = np.zeros((h, w), bool)
    box = flat.reshape(mh, mw)
    y1, x1 = min(h, top + mh), min(w, left + mw)
    out[top:y1, left:x1] = box[: y1 - top, : x1 - left]
    return out


def read_cvat(path: str | Path) -> list[ImageLabels]:
    """A "CVAT for images 1.1" XML export: polygons and brush masks (vessel), boxes and
    points (tip), per ``<image>``."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise LabelFormatError(f"{path}: not a CVAT XML file ({exc})") from exc
    out = []
    for im in root.iter("image"):
        try:
            size = (int(float(im.get("width", ""))), int(float(im.get("height", ""))))
        except ValueError:
            size = None
        labels = ImageLabels(
            image=Path(str(im.get("name", ""))).name,
            source=f"{path}#image={im.get('name')}",
            size=size,
        )
        try:
            for el in im:
                label = str(el.get("label", ""))
                if el.tag == "polygon":
                    pts = _cvat_points(str(el.get("points", "")))
                    labels.shapes.append(Shape(label, "polygon", pts))
                elif el.tag == "box":
                    xs = [float(el.get(k, "nan")) for k in ("xtl", "ytl", "xbr", "ybr")]
                    labels.shapes.append(Shape(label, "box", np.array(xs).reshape(2, 2)))
                elif el.tag == "points":
                    for p in _cvat_points(str(el.get("points", ""))):
                        labels.shapes.append(Shape(label, "point", p.reshape(1, 2)))
                elif el.tag == "mask" and size is not None:
                    labels.shapes.append(Shape(label, "mask", mask=_cvat_mask(el, size)))
        except ValueError as exc:
            raise LabelFormatError(f"{labels.source}: bad coordinates ({exc})") from exc
        out.append(labels)
    return out


def write_cvat(
    path: str | Path,
    images: Sequence[tuple[str, tuple[int, int]]],
    masks: dict[str, np.ndarray] | None = None,
    tips_px: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write a "CVAT for images 1.1" XML: ``vessel`` polygons and ``tip`` points."""
    masks, tips_px = masks or {}, tips_px or {}
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    for i, (name, (w, h)) in enumerate(images):
        im = ET.SubElement(
            root, "image", id=str(i), name=name, width=str(int(w)), height=str(int(h))
        )
        if name in masks:
            for p in mask_polygons(masks[name])[0]:
                ET.SubElement(
                    im,
                    "polygon",
                    label="vessel",
                    occluded="0",
                    source="manual",
                    points=";".join(f"{x:.2f},{y:.2f}" for x, y in p),
                    z_order="0",
                )
        if name in tips_px:
            x, y = np.asarray(tips_px[name], np.float64)
            ET.SubElement(
                im, "points", label="tip", occluded="0", source="manual", points=f"{x:.3f},{y:.3f}"
            )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
    return path
