"""YOLOv8 tip detector (ultralytics, AGPL-3.0): coarse search, full-resolution crop, ridge-end refinement."""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from kvd.perception.tip.base import TipDetection, TipDetector
from kvd.perception.tip.dataset import crop_window, shrink_frame
from kvd.perception.trust import check_trusted

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "models" / "tip_yolov8n.pt"
_PIP_LINE = "pip install 'kvd[yolo]'  (or: pip install ultralytics)"


def default_config_dir() -> Path:
    """Folder used as ``YOLO_CONFIG_DIR`` when the user has not set one."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "kvd" / "ultralytics"


def _install_fonts(user_dir: Path) -> None:
    # ultralytics downloads Arial.ttf on first use unless it finds it here; any TTF will do
    # for the (disabled) plots, and matplotlib ships DejaVuSans.
    import matplotlib

    src = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    user_dir.mkdir(parents=True, exist_ok=True)
    for name in ("Arial.ttf", "Arial.Unicode.ttf"):
        if not (user_dir / name).exists():
            shutil.copyfile(src, user_dir / name)


def import_ultralytics_offline() -> Any:
    """Import ultralytics set up to make no network calls, and return the module.

    Sets ``YOLO_OFFLINE=1`` and, unless already set, ``YOLO_CONFIG_DIR`` (see
    :func:`default_config_dir`), and puts a font where ultralytics looks for ``Arial.ttf``.

    Raises:
        ImportError: ultralytics is not installed (names the pip line).
    """
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ.setdefault("YOLO_CONFIG_DIR", str(default_config_dir()))
    _install_fonts(Path(os.environ["YOLO_CONFIG_DIR"]) / "Ultralytics")
    try:
        import ultralytics
        from ultralytics.utils import USER_CONFIG_DIR
    except ModuleNotFoundError as exc:
        raise ImportError(f"the YOLO tip detector needs ultralytics: {_PIP_LINE}") from exc
    # Imported earlier with another config dir: make sure the font is there too.
    _install_fonts(Path(USER_CONFIG_DIR))
    return ultralytics


@dataclass(frozen=True)
class YoloTipConfig:
    """Inference settings of :class:`YoloTipDetector`.

    Attributes:
        crop_px: Side of the square detector input (the training crop size), multiple of 32.
        coarse_factor: Downscale of the coarse view: a ``crop_px * coarse_factor`` window
            around the hint, or the whole frame when there is no hint; integer >= 1. Must match
            the training crops (``CropConfig.coarse_factor``).
        conf_threshold: Lowest box confidence accepted, in (0, 1).
        fine_stage: Re-detect on a full-resolution crop around each coarse candidate and keep
            the most confident (two or more times the inference time); False takes the best
            coarse box.
        candidates: Coarse candidates checked at full resolution, >= 1.
        fallback_factors: Finer whole-frame searches, run only when the coarse whole-frame
            search finds no candidate (off the sheath): a tip the network barely sees at
            ``coarse_factor`` (an unfamiliar look, a thin light wire) can show at 3x, 2x or
            full resolution. Their candidates are pooled for the full-resolution stage. Each
            costs about (coarse_factor / f)^2 coarse searches (together 2.6 s on one core for
            a 2448x2048 frame, 3x 0.2 s, 2x 0.5 s, 1x 1.9 s); () turns them off. Integers in
            [1, coarse_factor); None: those of (3, 2, 1) below ``coarse_factor``.
        refine: Move the fine box centre to the end of the dark wire ridge inside the box.
        refine_max_shift_px: Largest move the refinement may make, px (full resolution).
        device: torch device for inference.
    """

    crop_px: int = 192
    coarse_factor: int = 4
    conf_threshold: float = 0.1
    fine_stage: bool = True
    candidates: int = 3
    fallback_factors: tuple[int, ...] | None = None
    refine: bool = False
    refine_max_shift_px: float = 12.0
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.crop_px < 32 or self.crop_px % 32:
            raise ValueError(
                f"YoloTipConfig.crop_px must be a multiple of 32 >= 32, got {self.crop_px}"
            )
        if int(self.coarse_factor) != self.coarse_factor or self.coarse_factor < 1:
            raise ValueError(
                f"YoloTipConfig.coarse_factor must be an integer >= 1, got {self.coarse_factor}"
            )
        if not 0.0 < self.conf_threshold < 1.0:
            raise ValueError(
                f"YoloTipConfig.conf_threshold must be in (0, 1), got {self.conf_threshold}"
            )
        if self.fallback_factors is None:
            finer = tuple(f for f in (3, 2, 1) if f < self.coarse_factor)
            object.__setattr__(self, "fallback_factors", finer)
        bad = [
            f for f in self.fallback_factors or () if int(f) != f or not 1 <= f < self.coarse_factor
        ]
        if bad:
            raise ValueError(
                "YoloTipConfig.fallback_factors must be integers in [1, coarse_factor="
                f"{self.coarse_factor}), got {self.fallback_factors!r}"
            )
        if self.candidates < 1:
            raise ValueError(f"YoloTipConfig.candidates must be >= 1, got {self.candidates}")
        if not self.refine_max_shift_px >= 0.0:
            raise ValueError(
                f"YoloTipConfig.refine_max_shift_px must be >= 0, got {self.refine_max_shift_px}"
            )


class YoloTipDetector(TipDetector):
    """Two-stage YOLOv8 tip detector on full-resolution frames.

    A 5 MP frame is far larger than the network input, so: (1) coarse search on a
    ``coarse_factor``-downscaled window around the hint (the whole frame when there is none,
    or when the window finds nothing; then, if that finds nothing either, the whole frame at
    the finer ``fallback_factors``); (2) a ``crop_px`` full-resolution crop around the
    coarse hit, whose box centre (3) is optionally refined to the end of the dark wire ridge.

    Args:
        weights: Path of a trained ultralytics ``.pt``; None loads the shipped
            ``kvd/assets/models/tip_yolov8n.pt``.
        config: Inference settings.

    Raises:
        ImportError: ultralytics is missing (the message has the pip line).
        FileNotFoundError: The weights file does not exist (the message names it).
        UntrustedWeightsError: The file is neither shipped nor trained by this machine's kvd,
            and loading it (unpickling) was not trusted (:mod:`kvd.perception.trust`).
    """

    def __init__(self, weights: str | Path | None = None, config: YoloTipConfig | None = None):
        self.config = config or YoloTipConfig()
        path = Path(weights) if weights is not None else DEFAULT_WEIGHTS
        if not path.is_file():
            hint = " (train it with `kvd perception train-tip`)" if weights is None else ""
            raise FileNotFoundError(f"tip detector weights not found: {path}{hint}")
        self.weights = path
        check_trusted(path)  # ultralytics unpickles the file
        ultralytics = import_ultralytics_offline()
        import torch

        self.model = ultralytics.YOLO(str(path), task="detect")
        self._device = torch.device(self.config.device)
        self._net = self.model.model.float().fuse(verbose=False).eval().to(self._device)
        head = self._net.model[-1]
        if getattr(head, "nc", 1) != 1 or getattr(head, "end2end", False):
            raise ValueError(f"{path}: expected a one-class YOLOv8 detect model (the tip)")
        self.last_stage = ""
        self.last_fallback = False  # the last detect() ran the finer whole-frame searches

    def _predict(self, img: np.ndarray, k: int = 1) -> list[tuple[np.ndarray, float]]:
        """Up to ``k`` boxes (x0, y0, x1, y1) in ``img`` px with confidences, best first.

        Calls the network directly rather than ``YOLO.predict``: one class, one tip, so the
        best-scoring anchor is the answer (what NMS would rank first) and the predictor's
        letterboxing, NMS and result objects are pure overhead here. Further candidates are
        the next best anchors at least one box side away from those taken (a greedy NMS on
        centre distance). ``img`` sides must be multiples of 32 (crops and
        :func:`shrink_frame` outputs are).
        """
        import torch

        h, w = img.shape[:2]
        x = torch.from_numpy(np.ascontiguousarray(img)).to(self._device, torch.float32)
        x = (x / 255.0).expand(1, 3, h, w).contiguous()
        with torch.inference_mode():
            y = self._net(x)
        y = (y[0] if isinstance(y, (tuple, list)) else y)[0].cpu().numpy()
        scores = y[4]
        order = np.argsort(-scores)[: 20 * k]
        out: list[tuple[np.ndarray, float]] = []
        for j in order:
            conf = float(scores[j])
            if conf < self.config.conf_threshold or len(out) == k:
                break
            cx, cy, bw, bh = (float(v) for v in y[:4, j])
            if any(
                np.hypot(cx - 0.5 * (b[0] + b[2]), cy - 0.5 * (b[1] + b[3])) < b[2] - b[0]
                for b, _ in out
            ):
                continue
            out.append((np.array([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2]), conf))
        return out

    def _off_sheath(self, hits: list[tuple[np.ndarray, float]]) -> list[tuple[np.ndarray, float]]:
        """The boxes whose centre is not at the sheath exit (all of them without one)."""
        return [(b, c) for b, c in hits if not self.near_sheath(0.5 * (b[:2] + b[2:]))]

    def _whole_frame(
        self, frame: np.ndarray, factor: int, k: int
    ) -> list[tuple[np.ndarray, float]]:
        """Up to ``k`` boxes off the sheath from the whole frame downscaled by ``factor``, in
        full-resolution px."""
        return self._off_sheath(
            [(b * factor, c) for b, c in self._predict(shrink_frame(frame, factor), k)]
        )

    def _coarse(
        self, frame: np.ndarray, hint_px: np.ndarray | None
    ) -> list[tuple[np.ndarray, float]]:
        f, n, k = self.config.coarse_factor, self.config.crop_px, self.config.candidates
        # One more candidate when the sheath is known: the wire's proximal end is often one.
        k += int(self.sheath_px is not None)
        if hint_px is not None:
            crop, origin = crop_window(frame, hint_px, n, f)
            hits = self._off_sheath(
                [(b * f + np.tile(origin, 2), c) for b, c in self._predict(crop, k)]
            )
            if hits:
                return hits
        hits = self._whole_frame(frame, f, k)
        if hits or not self.config.fallback_factors:
            return hits
        # Nothing at the coarse scale: pool the candidates of every finer whole-frame search
        # (one scale alone may offer only a wrong one) and let the full-resolution stage pick.
        self.last_fallback = True
        pool: list[tuple[np.ndarray, float]] = []
        for g in self.config.fallback_factors:
            for b, c in self._whole_frame(frame, g, k):
                centre = 0.5 * (b[:2] + b[2:])
                if all(np.hypot(*(centre - 0.5 * (q[:2] + q[2:]))) > n / 4 for q, _ in pool):
                    pool.append((b, c))
        return sorted(pool, key=lambda h: -h[1])

    def detect(self, frame: np.ndarray, hint_px: np.ndarray | None = None) -> TipDetection | None:
        """Tip in full-resolution px, or None when neither stage finds one.

        With a sheath point (:meth:`set_sheath`), boxes centred within its radius are dropped
        in both stages: None rather than the wire's proximal end."""
        frame = np.asarray(frame)
        if frame.ndim != 2 or frame.dtype != np.uint8:
            raise ValueError(f"frame must be uint8 (H, W), got {frame.dtype} {frame.shape}")
        self.last_fallback = False
        coarse = self._coarse(frame, None if hint_px is None else np.asarray(hint_px, float))
        if not coarse:
            self.last_stage = "none"
            return None
        box, conf = coarse[0]
        self.last_stage = "coarse"
        if self.config.fine_stage:
            # The coarse view can mistake the wire's proximal end (where it leaves the sheath)
            # for the tip; the full-resolution view of each candidate decides.
            best = None
            for cbox, _ in coarse:
                crop, origin = crop_window(
                    frame, 0.5 * (cbox[:2] + cbox[2:]), self.config.crop_px, 1
                )
                fine = self._off_sheath(
                    [(b + np.tile(origin, 2), c) for b, c in self._predict(crop)]
                )
                if fine and (best is None or fine[0][1] > best[1]):
                    best = fine[0]
            if best is not None:
                box, conf = best
                self.last_stage = "fine"
        tip = 0.5 * (box[:2] + box[2:])
        if self.config.refine:
            tip = refine_tip(frame, tip, box, self.config.refine_max_shift_px)
        return TipDetection(tip_px=tip, confidence=min(1.0, conf), box_px=box)


def refine_tip(
    frame: np.ndarray, tip_px: np.ndarray, box_px: np.ndarray, max_shift_px: float
) -> np.ndarray:
    """Move a box-centre tip estimate to the end of the dark wire ridge in the box.

    The wire is the darkest structure in the box (threshold halfway between the darkest
    percentile and the median, which is background while the box is a few wire widths wide);
    its skeleton's end points are the candidate tips, and the one nearest the box centre wins.
    Hand-written from OpenCV/scikit-image pieces because no library finds "the end of a dark
    curve"; falls back to the box centre when nothing qualifies.

    Returns:
        (2,) refined tip in frame px.
    """
    from skimage.morphology import skeletonize

    h, w = frame.shape
    g = 0.25 * max_shift_px  # a little context: a coarse box can sit a few px off the tip
    x0, y0 = int(max(0, np.floor(box_px[0] - g))), int(max(0, np.floor(box_px[1] - g)))
    x1, y1 = int(min(w, np.ceil(box_px[2] + g))), int(min(h, np.ceil(box_px[3] + g)))
    if x1 - x0 < 4 or y1 - y0 < 4:
        return tip_px
    patch = cv2.GaussianBlur(frame[y0:y1, x0:x1], (0, 0), 1.0).astype(np.float32)
    dark, bg = np.percentile(patch, 2), np.median(patch)
    if bg - dark < 20:  # no contrast: no wire to refine on
        return tip_px
    wire = patch < 0.5 * (dark + bg)
    n, labels = cv2.connectedComponents(wire.astype(np.uint8), connectivity=8)
    if n <= 1:
        return tip_px
    c = np.asarray(tip_px) - [x0, y0]
    yy, xx = np.nonzero(labels)
    # the component holding the wire pixel nearest the box centre
    k = int(np.argmin((xx + 0.5 - c[0]) ** 2 + (yy + 0.5 - c[1]) ** 2))
    comp = labels == labels[yy[k], xx[k]]
    skel = skeletonize(comp)
    nb = cv2.filter2D(
        skel.astype(np.uint8), -1, np.ones((3, 3), np.float32), borderType=cv2.BORDER_CONSTANT
    )
    ends_y, ends_x = np.nonzero(skel & (nb == 2))
    if len(ends_x) == 0:
        return tip_px
    # end points on the box border are where the shaft leaves the box, not the tip
    inner = (ends_x > 1) & (ends_x < x1 - x0 - 2) & (ends_y > 1) & (ends_y < y1 - y0 - 2)
    if not inner.any():
        return tip_px
    ex, ey = ends_x[inner] + 0.5, ends_y[inner] + 0.5
    d = np.hypot(ex - c[0], ey - c[1])
    j = int(np.argmin(d))
    if d[j] > max_shift_px:
        return tip_px
    return np.array([ex[j] + x0, ey[j] + y0], dtype=np.float64)
