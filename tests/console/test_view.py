"""The live view's drawing: overlays switch on and off, contours follow the mask."""

from __future__ import annotations

import numpy as np

from kvd.console.view import OVERLAYS, ViewFrame, encode_jpeg, mask_contours, render_view


def _view() -> ViewFrame:
    frame = np.full((200, 240), 128, np.uint8)
    mask = np.zeros((200, 240), bool)
    mask[40:160, 60:180] = True
    return ViewFrame(
        seq=1,
        frame=frame,
        tip_px=np.array([100.0, 150.0]),
        trail_px=np.array([[100.0, 190.0], [100.0, 170.0], [100.0, 150.0]]),
        path_px=np.array([[100.0, 140.0 - i] for i in range(80)]),
        target_px=np.array([100.0, 50.0]),
        contours_px=mask_contours(mask),
    )


def test_contours_outline_the_mask():
    mask = np.zeros((100, 100), bool)
    mask[20:60, 30:80] = True
    (c,) = mask_contours(mask)
    assert c[:, 0].min() >= 29 and c[:, 0].max() <= 81
    assert c[:, 1].min() >= 19 and c[:, 1].max() <= 61


def test_each_overlay_draws_only_its_marks():
    v = _view()
    plain = render_view(v, 240, frozenset()).astype(int)
    assert np.all(plain == 128)
    for name, (x, y) in {"tip": (100, 150), "target": (100, 50), "path": (100, 100)}.items():
        img = render_view(v, 240, frozenset({name})).astype(int)
        assert np.abs(img[y, x] - 128).max() > 40, name
        others = [n for n in ("tip", "target", "path") if n != name]
        for o in others:
            ox, oy = {"tip": (100, 150), "target": (100, 50), "path": (100, 100)}[o]
            if (ox, oy) != (x, y):
                assert np.all(img[oy, ox] == 128), (name, o)
    contour = render_view(v, 240, frozenset({"contour"})).astype(int)
    assert np.abs(contour[100, 60] - 128).max() > 40 and np.all(contour[100, 120] == 128)


def test_the_view_shrinks_to_its_width_and_encodes():
    v = _view()
    img = render_view(v, 120, frozenset(OVERLAYS))
    assert img.shape == (100, 120, 3)
    assert render_view(v, 1000, frozenset()).shape == (200, 240, 3)  # never enlarged
    assert encode_jpeg(img)[:2] == b"\xff\xd8"
