"""Fuzzing the knowledge stage's inputs: wrong dtype or shape, empty, all-black, all-white
frames, NaN targets and calibrations. Each gives a result or a typed error."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from kvd.knowledge import (
    Knowledge,
    KnowledgeInputError,
    NoTipError,
    knowledge_for_frame,
)
from kvd.perception.tip import TipDetection, TipDetector
from kvd.planning import PlanningError
from tests.helpers import fuzz_examples

TYPED = (KnowledgeInputError, PlanningError, NoTipError)
SLOW = pytest.mark.slow


class ThresholdSegmenter:
    """Dark pixels are vessel (a stand-in for FR-UNet that runs in microseconds)."""

    def segment(self, frame: np.ndarray) -> np.ndarray:
        return frame < 200


class DarkestPixel(TipDetector):
    """The darkest pixel is the tip, when it is dark enough (the wire is darker than the lumen)."""

    def detect(self, frame, hint_px=None):
        if frame.min() > 60:
            return None
        y, x = np.unravel_index(np.argmin(frame), frame.shape)
        return TipDetection(np.array([x, y], dtype=np.float64), 1.0)


dtypes = st.sampled_from([np.uint8, np.uint16, np.int16, np.float32, np.float64, np.bool_])
shapes = st.one_of(
    hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=6),
    st.tuples(st.integers(8, 48), st.integers(8, 48)),
    st.tuples(st.integers(8, 32), st.integers(8, 32), st.sampled_from([1, 3, 4])),
)


@st.composite
def frames(draw):
    kind = draw(st.sampled_from(["random", "black", "white", "noise+wire", "any"]))
    if kind == "any":
        return draw(hnp.arrays(draw(dtypes), draw(shapes)))
    h, w = draw(st.integers(8, 48)), draw(st.integers(8, 48))
    if kind == "black":
        return np.zeros((h, w), np.uint8)
    if kind == "white":
        return np.full((h, w), 255, np.uint8)
    frame = draw(hnp.arrays(np.uint8, (h, w)))
    if kind == "noise+wire":
        frame[h // 2, : w // 2] = 10
    return frame


points = st.one_of(
    st.tuples(st.floats(-10, 60), st.floats(-10, 60)),
    st.tuples(st.floats(allow_nan=True, allow_infinity=True), st.floats()),
    st.lists(st.floats(0, 40), max_size=3),
    st.just("here"),
)
scales = st.one_of(
    st.none(),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.1, float("nan")]),
)


@settings(max_examples=fuzz_examples(1.0))
@given(frame=frames(), target=points, mm_per_px=scales, tip=st.none() | points)
def test_fuzz_knowledge_for_frame(frame, target, mm_per_px, tip):
    try:
        res = knowledge_for_frame(
            frame, target, ThresholdSegmenter(), DarkestPixel(), tip_px=tip, mm_per_px=mm_per_px
        )
    except TYPED as exc:
        assert str(exc)
    else:
        assert res.vessels.mask.shape == frame.shape
        if res.path is not None and mm_per_px is not None:
            assert np.isfinite(res.path.length_mm)


@settings(max_examples=fuzz_examples(1.0))
@given(first=frames(), later=st.lists(frames(), max_size=3), target=points, mm_per_px=scales)
def test_fuzz_knowledge_episode(first, later, target, mm_per_px):
    k = Knowledge(ThresholdSegmenter(), DarkestPixel(), max_missed=1)
    try:
        k.reset(first, target, mm_per_px=mm_per_px)
    except TYPED as exc:
        assert str(exc)
        return
    for frame in later:
        try:
            det = k.update(frame)
        except KnowledgeInputError as exc:
            assert "frame" in str(exc)
        else:
            assert det is None or np.isfinite(det.tip_px).all()


@pytest.mark.torch
@pytest.mark.parametrize(
    "frame, error",
    [
        # all black, all white: an FR-UNet forward pass each (~2-5 s on 2 cores)
        pytest.param(np.zeros((64, 80), np.uint8), (PlanningError, NoTipError), marks=SLOW),
        pytest.param(np.full((64, 80), 255, np.uint8), (PlanningError, NoTipError), marks=SLOW),
        (np.zeros((64, 80), np.float32), KnowledgeInputError),
        (np.zeros((64, 80, 3), np.uint8), KnowledgeInputError),
        (np.zeros((0, 0), np.uint8), KnowledgeInputError),
    ],
)
def test_fr_unet_knowledge_on_degenerate_frames(frame, error):
    pytest.importorskip("torch")
    from kvd.perception.segmentation import VesselSegmenter

    k = Knowledge(VesselSegmenter(), DarkestPixel())
    with pytest.raises(error):
        k.reset(frame, (40.0, 20.0), mm_per_px=0.4)
    with pytest.raises(KnowledgeInputError, match="mm_per_px"):
        k.reset(np.zeros((64, 80), np.uint8), (40.0, 20.0), mm_per_px=float("nan"))
