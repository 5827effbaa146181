"""Quasi-static guidewire: rest shape, rotation, friction contact, stalls, branch choice."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kvd.phantom.sdf import SDFGrid
from kvd.sim.rod import Guidewire, RodConfig, RodStepResult

UP = np.array([0.0, 1.0, 0.0])
MU = 0.08  # friction is part of every behaviour test


def _cfg(**kw: object) -> RodConfig:
    return RodConfig(friction_coefficient=MU, **kw)  # type: ignore[arg-type]


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (a filleted union of two lumens)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1.0 - h) + a * h - k * h * (1.0 - h)


def _tube(radius_mm: float, length_mm: float = 160.0) -> SDFGrid:
    """Straight tube along +y from y = -10."""
    r = radius_mm + 2.0
    return SDFGrid.from_function(
        lambda p: np.hypot(p[:, 0], p[:, 2]) - radius_mm, [-r, -10, -r], [r, length_mm, r], 0.5
    )


def _tip_angle_deg(rod: Guidewire) -> float:
    return math.degrees(math.acos(np.clip(rod.tip_direction @ rod.base_direction, -1.0, 1.0)))


def _lateral(rod: Guidewire) -> np.ndarray:
    d = rod.tip_direction
    return d - (d @ UP) * UP


@pytest.fixture(scope="module")
def wide_tube() -> SDFGrid:
    return _tube(10.0)


def test_config_validation_names_field() -> None:
    with pytest.raises(ValueError, match="friction_coefficient"):
        RodConfig(friction_coefficient=-0.1)
    with pytest.raises(ValueError, match="segment_length_mm"):
        RodConfig(segment_length_mm=0.0)
    with pytest.raises(ValueError, match="min_increment_mm"):
        RodConfig(translation_increment_mm=0.5, min_increment_mm=1.0)


def test_rest_shape_kept_in_free_space(wide_tube: SDFGrid) -> None:
    rod = Guidewire(wide_tube, np.zeros(3), UP, _cfg())
    assert abs(_tip_angle_deg(rod) - 45.0) < 1.0
    for _ in range(10):
        res = rod.step(10.0, 0.0)
        assert not res.stalled
    assert rod.inserted_mm == pytest.approx(120.0)
    assert abs(_tip_angle_deg(rod) - 45.0) < 3.0
    # Segments stay inextensible, the wire stays straight behind the tip.
    seg = np.linalg.norm(np.diff(rod.nodes_mm[1:], axis=0), axis=1)
    assert np.allclose(seg, 2.0, atol=0.01)
    assert abs(rod.nodes_mm[-12, 0]) < 0.5 and abs(rod.nodes_mm[-12, 2]) < 0.5


def test_rotation_180_mirrors_tip(wide_tube: SDFGrid) -> None:
    rod = Guidewire(wide_tube, np.zeros(3), UP, _cfg())
    rod.reset(rotation_deg=30.0, inserted_mm=60.0)
    before = _lateral(rod)
    res = rod.step(0.0, 180.0)
    after = _lateral(rod)
    assert res.rotation_deg == pytest.approx(180.0)
    assert rod.rotation_deg == pytest.approx(210.0)
    assert np.linalg.norm(before) > 0.5  # the tip is really bent
    assert np.linalg.norm(after + before) < 0.05 * np.linalg.norm(before)
    # Positive rotation is counter-clockwise seen from the proximal end (looking along +y):
    # with +z up and +x right in that view, a quarter turn takes a tip bent toward +x to +z.
    rod.reset(rotation_deg=0.0, inserted_mm=60.0)
    assert _lateral(rod)[0] > 0.5
    rod.step(0.0, 90.0)
    assert _lateral(rod)[2] > 0.5


def test_push_then_pull_returns_tip(wide_tube: SDFGrid) -> None:
    rod = Guidewire(wide_tube, np.zeros(3), UP, _cfg())
    rod.reset(rotation_deg=0.0, inserted_mm=40.0)
    start = rod.tip_mm
    a = rod.step(20.0, 0.0)
    b = rod.step(-20.0, 0.0)
    assert a.translation_mm == pytest.approx(20.0) and b.translation_mm == pytest.approx(-20.0)
    assert np.linalg.norm(rod.tip_mm - start) < 1.0


def test_min_inserted_clamped(wide_tube: SDFGrid) -> None:
    rod = Guidewire(wide_tube, np.zeros(3), UP, _cfg(min_inserted_mm=10.0))
    rod.reset(inserted_mm=20.0)
    res = rod.step(-30.0, 0.0)
    assert res.clamped and not res.stalled
    assert res.translation_mm == pytest.approx(-10.0)
    assert rod.inserted_mm == pytest.approx(10.0)


@pytest.fixture(scope="module")
def lip_tube() -> SDFGrid:
    """A 5 mm tube with a smooth 1.2 mm ridge (a lip) around it at y = 50."""

    def fn(p: np.ndarray) -> np.ndarray:
        radius = 5.0 - 1.2 * np.exp(-(((p[:, 1] - 50.0) / 2.0) ** 2))
        return np.hypot(p[:, 0], p[:, 2]) - radius

    return SDFGrid.from_function(fn, [-7, -10, -7], [7, 130, 7], 0.5)


def test_tip_slides_over_lip(lip_tube: SDFGrid) -> None:
    rod = Guidewire(lip_tube, np.zeros(3), UP, _cfg())
    rod.reset(rotation_deg=0.0, inserted_mm=30.0)  # tip bent into the wall, short of the lip
    assert rod.tip_mm[1] < 45.0
    worst = 0.0
    for _ in range(25):
        res = rod.step(2.0, 0.0)
        assert not res.stalled
        worst = max(worst, res.max_penetration_mm)
    assert rod.tip_mm[1] > 65.0  # well past the lip at y = 50
    assert worst < 0.1


@pytest.fixture(scope="module")
def blind_tube() -> SDFGrid:
    """A 3 mm tube closed by a hemispherical cap ending at y = 43."""

    def fn(p: np.ndarray) -> np.ndarray:
        side = np.hypot(p[:, 0], p[:, 2]) - 3.0
        cap = np.linalg.norm(p - np.array([0.0, 40.0, 0.0]), axis=1) - 3.0
        return np.where(p[:, 1] < 40.0, side, cap)

    return SDFGrid.from_function(fn, [-5, -10, -5], [5, 50, 5], 0.5)


def test_head_on_push_into_blind_end_stalls(blind_tube: SDFGrid) -> None:
    rod = Guidewire(blind_tube, np.zeros(3), UP, _cfg())
    rod.reset(inserted_mm=20.0)
    results = [rod.step(20.0, 0.0) for _ in range(6)]
    # The soft tip folds over (prolapses) and its loop takes up some wire, but once the stiff
    # shaft reaches the end the drive must slip.
    assert any(r.stalled for r in results)
    assert sum(r.translation_mm for r in results) < 100.0
    assert rod.tip_mm[1] < 43.0
    # A jammed loop converges slowly (see the rod's limitations); the clean-up still holds it.
    assert max(r.max_stretch for r in results) < 0.1
    assert max(r.max_penetration_mm for r in results) < 0.1
    assert np.all(np.isfinite(rod.nodes_mm))
    # Pulling back out of the jam works.
    back = rod.step(-10.0, 0.0)
    assert back.translation_mm == pytest.approx(-10.0) and not back.stalled


@pytest.fixture(scope="module")
def y_branch() -> tuple[SDFGrid, np.ndarray, np.ndarray]:
    """A 4 mm main tube along +y and a 3 mm branch leaving at y = 40 toward +x (35 deg).

    The main tube is narrower than the tip's 4.6 mm offset, so the tip rides on the wall.
    """
    ost = np.array([0.0, 40.0, 0.0])
    axis = np.array([math.sin(math.radians(35.0)), math.cos(math.radians(35.0)), 0.0])

    def fn(p: np.ndarray) -> np.ndarray:
        main = np.hypot(p[:, 0], p[:, 2]) - 4.0
        q = p - ost
        t = np.clip(q @ axis, 0.0, None)
        branch = np.linalg.norm(q - t[:, None] * axis, axis=1) - 3.0
        return _smin(main, branch, 1.0)

    return SDFGrid.from_function(fn, [-8, -10, -8], [50, 110, 8], 0.5), ost, axis


def _in_branch(tip: np.ndarray, ost: np.ndarray, axis: np.ndarray) -> bool:
    q = tip - ost
    t = q @ axis
    return bool(t > 10.0 and np.linalg.norm(q - t * axis) < 3.0 and tip[0] > 5.0)


@pytest.mark.parametrize(("rotation_deg", "expect_branch"), [(0.0, True), (180.0, False)])
def test_branch_choice_follows_tip_rotation(
    y_branch: tuple[SDFGrid, np.ndarray, np.ndarray], rotation_deg: float, expect_branch: bool
) -> None:
    sdf, ost, axis = y_branch
    rod = Guidewire(sdf, np.zeros(3), UP, _cfg())  # rotation 0: tip bent toward +x (the branch)
    rod.reset(rotation_deg=rotation_deg, inserted_mm=25.0)
    for _ in range(20):
        rod.step(2.0, 0.0)
    assert _in_branch(rod.tip_mm, ost, axis) == expect_branch
    if not expect_branch:
        assert rod.tip_mm[1] > 60.0 and abs(rod.tip_mm[0]) < 4.0  # went on up the main tube


def test_result_fields_and_determinism(wide_tube: SDFGrid) -> None:
    rng = np.random.default_rng(3)
    actions = [(rng.uniform(-20, 20), rng.uniform(-90, 90)) for _ in range(30)]
    runs = []
    for _ in range(2):
        rod = Guidewire(wide_tube, np.zeros(3), UP, _cfg())
        rod.reset(rotation_deg=10.0, inserted_mm=60.0)
        out = [rod.step(t, r) for t, r in actions]
        runs.append((rod.nodes_mm, out))
    assert np.array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
    res = runs[0][1][0]
    assert isinstance(res, RodStepResult)
    assert res.n_increments >= math.ceil(abs(actions[0][1]) / 10.0)


def test_bad_inputs_rejected(wide_tube: SDFGrid) -> None:
    rod = Guidewire(wide_tube, np.zeros(3), UP, _cfg())
    with pytest.raises(ValueError, match="finite"):
        rod.step(float("nan"), 0.0)
    with pytest.raises(ValueError, match="start_direction"):
        Guidewire(wide_tube, np.zeros(3), np.zeros(3))


# ---------------------------------------------------------------- on the phantoms
phantom_mod = pytest.importorskip("kvd.phantom")


@pytest.fixture(scope="module")
def default_phantom():  # type: ignore[no-untyped-def]
    return phantom_mod.Phantom.default()


def _rod_on(ph, **kw: object) -> Guidewire:  # type: ignore[no-untyped-def]
    return Guidewire(ph.sdf, ph.start_position_mm, ph.start_direction, _cfg(**kw))


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_random_actions_on_random_phantoms(seed: int) -> None:
    """334 random full-range actions on each of three random phantoms (1,002 in all)."""
    ph = phantom_mod.Phantom.random(seed)
    rod = _rod_on(ph)
    rng = np.random.default_rng(seed)
    worst_pen = 0.0
    worst_stretch = 0.0
    for i in range(334):
        if i % 50 == 0:
            rod.reset(
                rotation_deg=float(rng.uniform(-180, 180)), inserted_mm=float(rng.uniform(20, 200))
            )
        res = rod.step(float(rng.uniform(-20, 20)), float(rng.uniform(-90, 90)))
        worst_pen = max(worst_pen, res.max_penetration_mm)
        worst_stretch = max(worst_stretch, res.max_stretch)
        assert res.nonfinite == 0
        assert np.all(np.isfinite(rod.nodes_mm))
        assert abs(res.translation_mm) <= 20.0 + 1e-9
    assert worst_pen < 0.1
    assert worst_stretch < 0.05
    # Every node is inside the lumen (SDF < 0 at the wire axis).
    phi, _ = ph.sdf.query(rod.nodes_mm[1:])
    assert np.all(phi < 0.0)


def test_determinism_on_phantom(default_phantom) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(5)
    actions = [(rng.uniform(-20, 20), rng.uniform(-90, 90)) for _ in range(40)]
    finals = []
    for _ in range(2):
        rod = _rod_on(default_phantom)
        rod.reset(rotation_deg=45.0, inserted_mm=120.0)
        results = [rod.step(t, r) for t, r in actions]
        finals.append((rod.nodes_mm, rod.contact_forces_n, results))
    assert np.array_equal(finals[0][0], finals[1][0])
    assert np.array_equal(finals[0][1], finals[1][1])
    assert finals[0][2] == finals[1][2]


@pytest.mark.parametrize("inserted_mm", [60.0, 120.0])
def test_push_pull_returns_tip_in_phantom(default_phantom, inserted_mm: float) -> None:  # type: ignore[no-untyped-def]
    rod = _rod_on(default_phantom)
    rod.reset(rotation_deg=300.0, inserted_mm=inserted_mm)
    start = rod.tip_mm
    a = rod.step(20.0, 0.0)
    b = rod.step(-a.translation_mm, 0.0)
    assert a.translation_mm > 10.0
    assert b.translation_mm == pytest.approx(-a.translation_mm)
    assert np.linalg.norm(rod.tip_mm - start) < 1.0


def test_branch_choice_follows_tip_rotation_on_the_default_phantom(default_phantom) -> None:  # type: ignore[no-untyped-def]
    """Straight pushes from the descending aorta: the tip's rotation decides the branch.

    On 'arch-I' the wire pressed on the outer curvature drops into the first ostium it meets
    (the LSA) unless the angled tip leads it along the arch: turned toward the ascending
    aorta (image left) it passes the LSA and LCA and enters the BCA.
    """
    from kvd.phantom.navigation import vessel_at

    ends = {}
    for rot in range(0, 360, 20):
        rod = _rod_on(default_phantom)
        rod.reset(rotation_deg=float(rot), inserted_mm=100.0)
        for _ in range(30):
            rod.step(5.0, 0.0)
        ends[rot] = vessel_at(default_phantom, rod.tip_mm)
    reached = list(ends.values())
    assert reached.count("LSA") >= 9, ends
    assert reached.count("BCA") >= 2, ends
    # The rotations that pass the LSA point the tip toward the ascending aorta (-x).
    for rot, vessel in ends.items():
        if vessel == "BCA":
            tip_dir = _rod_on(default_phantom)
            tip_dir.reset(rotation_deg=float(rot), inserted_mm=100.0)
            assert tip_dir.tip_direction[0] < -0.3, (rot, ends)
