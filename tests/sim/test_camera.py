"""Sim camera: calibration, lumen mask, wire drawing, appearance randomization."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import cKDTree

from kvd.sim.camera import Appearance, AppearanceConfig, CameraConfig, SimCamera, vessel_bounds_mm

W, H = 480, 400


def _tube(points, radius_mm):
    """A hand-made vessel: a polyline resampled every 0.5 mm with a constant radius."""
    pts = np.asarray(points, dtype=float)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    t = np.linspace(0.0, s[-1], int(np.ceil(s[-1] / 0.5)) + 1)
    c = np.stack([np.interp(t, s, pts[:, d]) for d in range(3)], axis=1)
    return SimpleNamespace(centerline_mm=c, radius_mm=np.full(len(c), float(radius_mm)))


@pytest.fixture(scope="module")
def phantom():
    th = np.linspace(0.0, np.pi, 120)
    arch = np.stack([40 * np.cos(th), 40 * np.sin(th), np.zeros_like(th)], axis=1)
    aorta = np.r_[[[40.0, -110.0, 0.0]], arch[1:], [[-40.0, -40.0, 0.0]]]
    vessels = {
        "aorta": _tube(aorta, 10.0),
        "LSA": _tube([[25, 31, 0], [35, 80, 0]], 4.0),
        "LCA": _tube([[0, 40, 0], [0, 90, 0]], 3.5),
        "BCA": _tube([[-25, 31, 0], [-35, 85, 0]], 5.0),
    }
    return SimpleNamespace(name="hand-made", vessels=vessels)


@pytest.fixture(scope="module")
def cam(phantom):
    return SimCamera(phantom, CameraConfig(width_px=W, height_px=H))


def _wire():
    y = np.linspace(-100.0, 20.0, 241)
    return np.stack([np.full_like(y, 40.0), y, np.zeros_like(y)], axis=1)


def test_calibration_round_trip_and_fit(cam, phantom):
    cal = cam.calibration
    pts = np.array([[0.0, 0.0], [12.5, -33.0], [-41.0, 88.0]])
    np.testing.assert_allclose(cal.px_to_mm(cal.mm_to_px(pts)), pts, atol=1e-9)
    lo, hi = vessel_bounds_mm(phantom)
    corners = cal.mm_to_px(np.array([lo, hi]))
    margin_px = cam.config.margin_mm / cal.mm_per_px
    assert corners[:, 0].min() >= margin_px - 1 and corners[:, 0].max() <= W - margin_px + 1
    assert corners[:, 1].min() >= margin_px - 1 and corners[:, 1].max() <= H - margin_px + 1
    # The fitted view is tight on one axis (the phantom fills the frame).
    spans = (hi - lo + 2 * cam.config.margin_mm) / cal.mm_per_px
    assert max(spans[0] / W, spans[1] / H) == pytest.approx(1.0, abs=1e-6)


def test_explicit_mm_per_px_is_used(phantom):
    c = SimCamera(phantom, CameraConfig(width_px=64, height_px=64, mm_per_px=0.5))
    assert c.calibration.mm_per_px == 0.5


def test_lumen_mask_covers_centerlines_and_not_far_background(cam, phantom):
    mask = cam.lumen_mask()
    assert mask.shape == (H, W) and mask.dtype == bool
    cal = cam.calibration
    vv, uu = np.mgrid[0:H, 0:W]
    pix_mm = cal.px_to_mm(np.stack([uu + 0.5, vv + 0.5], axis=-1).reshape(-1, 2))
    clearance = np.full(H * W, np.inf)
    for v in phantom.vessels.values():
        uv = np.floor(cal.mm_to_px(v.centerline_mm)).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        assert mask[uv[inside, 1], uv[inside, 0]].all()
        dist, idx = cKDTree(v.centerline_mm[:, :2]).query(pix_mm)
        clearance = np.minimum(clearance, dist - v.radius_mm[idx])
    clearance = clearance.reshape(H, W)
    # Pixels farther than ~1.5 px outside every tube are background; deep inside is lumen.
    assert not mask[clearance > 1.5 * cal.mm_per_px].any()
    assert mask[clearance < -1.5 * cal.mm_per_px].all()
    assert mask.mean() < 0.5  # the lumen is a small part of the view


def test_wire_is_drawn_dark_with_darker_tip(cam):
    wire = _wire()
    frame = cam.render(wire, rng=np.random.default_rng(3))
    empty = cam.render(None, rng=np.random.default_rng(3))
    uv = np.floor(cam.calibration.mm_to_px(wire)).astype(int)
    on_wire = frame[uv[:, 1], uv[:, 0]].astype(float)
    behind = empty[uv[:, 1], uv[:, 0]].astype(float)
    assert (on_wire < behind - 60).all()
    n_tip = int(cam.config.tip_length_mm / 0.5) - 1
    assert on_wire[-n_tip:].mean() < on_wire[:-40].mean() - 10
    # Far from the wire the frame is the same as without it (same noise draw).
    far = np.abs(np.arange(W) - uv[0, 0]) > 10
    np.testing.assert_array_equal(frame[:, far], empty[:, far])


def test_render_is_reproducible_by_rng_and_does_not_modify_cache(cam):
    a = cam.render(_wire(), rng=np.random.default_rng(5))
    b = cam.render(_wire(), rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    bg = cam.background().copy()
    cam.render(_wire())
    np.testing.assert_array_equal(cam.background(), bg)
    assert a.dtype == np.uint8 and a.shape == (H, W)


def test_appearance_sampling_reproducible_and_varied(phantom):
    cfg = AppearanceConfig()
    a1 = cfg.sample(np.random.default_rng(1))
    assert a1 == cfg.sample(np.random.default_rng(1))
    draws = {cfg.sample(np.random.default_rng(s)) for s in range(5)}
    assert len(draws) == 5
    small = CameraConfig(width_px=160, height_px=128)
    c1 = SimCamera(phantom, small, a1)
    c1b = SimCamera(phantom, small, cfg.sample(np.random.default_rng(1)))
    c2 = SimCamera(phantom, small, cfg.sample(np.random.default_rng(2)))
    np.testing.assert_array_equal(c1.background(), c1b.background())
    assert np.abs(c1.background().astype(int) - c2.background().astype(int)).mean() > 2
    assert c1.calibration != c2.calibration


def test_pose_jitter_moves_image_and_calibration_consistently(phantom):
    small = CameraConfig(width_px=160, height_px=128)
    base = SimCamera(phantom, small)
    moved = SimCamera(phantom, small, Appearance(shift_mm=(5.0, -3.0)))
    p = np.array([10.0, 20.0])
    shift_px = moved.calibration.mm_to_px(p) - base.calibration.mm_to_px(p)
    np.testing.assert_allclose(shift_px, [5.0, 3.0] / np.float64(base.calibration.mm_per_px))
    # The lumen mask moved with it.
    m0, m1 = base.lumen_mask(), moved.lumen_mask()
    c0 = np.argwhere(m0).mean(axis=0)
    c1 = np.argwhere(m1).mean(axis=0)
    np.testing.assert_allclose(c1 - c0, shift_px[::-1], atol=0.5)


def _noise_std(camera):
    """Std of the sensor noise of one wire-free frame over the whole image."""
    frame = camera.render(None, rng=np.random.default_rng(3)).astype(np.float64)
    return float((frame - camera.background()).std())


def test_binned_noise_matches_a_downsampled_sensor_frame(phantom):
    import cv2

    sigma = 6.0
    look = Appearance(noise_sigma=sigma)
    plain = SimCamera(phantom, CameraConfig(width_px=160, height_px=128), look)
    binned = SimCamera(
        phantom, CameraConfig(width_px=160, height_px=128, sensor_width_px=640), look
    )
    sensor = SimCamera(phantom, CameraConfig(width_px=640, height_px=512), look)
    assert binned.config.binning == 4.0 and plain.config.binning == 1.0
    assert binned.noise_sigma == pytest.approx(sigma / 4) and plain.noise_sigma == sigma
    assert _noise_std(plain) == pytest.approx(sigma, rel=0.1)
    assert _noise_std(binned) == pytest.approx(sigma / 4, abs=0.2)
    # What the 640 px sensor's frame looks like at 160 px, area-averaged as the env does.
    frame = sensor.render(None, rng=np.random.default_rng(3)).astype(np.float32)
    small = cv2.resize(frame, (160, 128), interpolation=cv2.INTER_AREA)
    clean = cv2.resize(
        sensor.background().astype(np.float32), (160, 128), interpolation=cv2.INTER_AREA
    )
    assert float((small - clean).std()) == pytest.approx(_noise_std(binned), abs=0.2)
    # The wire keeps its gray level: its stroke is drawn darker by the binned noise's offset.
    big = CameraConfig(width_px=W, height_px=H)
    wire_plain = SimCamera(phantom, big, look).render(_wire(), rng=np.random.default_rng(4))
    cam_binned = SimCamera(
        phantom, CameraConfig(width_px=W, height_px=H, sensor_width_px=4 * W), look
    )
    wire_binned = cam_binned.render(_wire(), rng=np.random.default_rng(4))
    on_wire = wire_plain.astype(int) < cam_binned.background().astype(int) - 60
    assert on_wire.sum() > 50
    assert abs(wire_binned[on_wire].mean() - wire_plain[on_wire].mean()) < 3
    assert wire_binned[on_wire].std() < wire_plain[on_wire].std()


@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (CameraConfig, {"width_px": 8}, "width_px"),
        (CameraConfig, {"mm_per_px": -1.0}, "mm_per_px"),
        (CameraConfig, {"noise_bank_size": 0}, "noise_bank_size"),
        (CameraConfig, {"width_px": 640, "sensor_width_px": 320}, "sensor_width_px"),
        (Appearance, {"contrast": 0.0}, "contrast"),
        (Appearance, {"wire_level": 1.5}, "wire_level"),
        (AppearanceConfig, {"noise_sigma": (5.0, 1.0)}, "noise_sigma"),
    ],
)
def test_configs_validate(cls, kwargs, field):
    with pytest.raises(ValueError, match=field):
        cls(**kwargs)


def test_foreign_style_is_outside_the_training_look(phantom):
    """The held-out style: a lighter-than-lumen wire, dark background, side light."""
    from kvd.sim.camera import FOREIGN_APPEARANCE, appearance_style, foreign_style

    cfg = CameraConfig(width_px=W, height_px=H, seed=1)
    nominal = SimCamera(phantom, cfg)
    foreign = SimCamera(phantom, cfg, FOREIGN_APPEARANCE)
    mask = nominal.lumen_mask()
    wire = np.array([[40.0, -100.0, 0.0], [40.0, -40.0, 0.0], [38.0, -20.0, 0.0]])
    f_nom = nominal.render(wire, rng=np.random.default_rng(0)).astype(float)
    f_for = foreign.render(wire, rng=np.random.default_rng(0)).astype(float)
    on_wire = nominal.render(wire, rng=np.random.default_rng(0)) < 80
    lumen_only = mask & ~on_wire
    # nominal: the wire is darker than the lumen; foreign: lighter
    assert f_nom[on_wire].mean() < f_nom[lumen_only].mean() - 40
    assert f_for[on_wire].mean() > f_for[lumen_only].mean() + 40
    # dark surround instead of the light table
    assert f_for[~mask].mean() < f_nom[~mask].mean() - 40
    # the side light makes one half of the background brighter than the other
    bg = foreign.background().astype(float)
    assert bg[:, W - 20 :].mean() > bg[:, :20].mean() + 5
    # the style's draws keep its gray levels and vary the jittered fields only
    a = foreign_style().sample(np.random.default_rng(3))
    assert a.wire_level == FOREIGN_APPEARANCE.wire_level and a.light_gradient > 0
    assert appearance_style("training") == AppearanceConfig()
    with pytest.raises(ValueError, match="appearance style"):
        appearance_style("nope")


def test_new_appearance_fields_leave_the_nominal_render_unchanged(phantom):
    cfg = CameraConfig(width_px=W, height_px=H, seed=2)
    a = AppearanceConfig().sample(np.random.default_rng(5))
    assert a.light_gradient == 0.0  # training randomization never adds a side light
    cam = SimCamera(phantom, cfg, a)
    again = SimCamera(phantom, cfg, Appearance(**{**a.__dict__}))
    assert np.array_equal(cam.background(), again.background())
    with pytest.raises(ValueError, match="light_gradient"):
        Appearance(light_gradient=-0.1)
