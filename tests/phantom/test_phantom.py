"""Tests of the Phantom: lumen SDF, targets, start pose, centerline path, save/load."""

from __future__ import annotations

import numpy as np
import pytest

from kvd.phantom import TARGETS, Phantom, SDFGrid
from kvd.phantom.geometry import NAMED_PARAMS
from kvd.phantom.lumen import build_lumen_sdf
from kvd.phantom.phantom import draw_params


@pytest.fixture(scope="module")
def phantom() -> Phantom:
    return Phantom.default()


def _frame(vessel, i):
    """Unit tangent and two unit normals of a centerline at index i."""
    c = vessel.centerline_mm
    t = c[min(i + 1, len(c) - 1)] - c[max(i - 1, 0)]
    t /= np.linalg.norm(t)
    n1 = np.cross(t, [0.0, 0.0, 1.0])
    n1 /= np.linalg.norm(n1)
    return t, n1, np.cross(t, n1)


def _plain_wall_samples(phantom):
    """Aorta centerline indices away from the ostia and the capped ends."""
    aorta = phantom.vessels["aorta"]
    ost = [phantom.vessels[n].ostium_index for n in ("BCA", "LCA", "LSA")]
    idx = np.arange(40, len(aorta.centerline_mm) - 60, 25)
    return [int(i) for i in idx if min(abs(i - o) for o in ost) > 50]


def test_default_is_fixed_and_named(phantom):
    again = Phantom.default()
    assert again.equals(phantom)
    assert again is not phantom
    fresh = Phantom.from_params(NAMED_PARAMS["arch-I"])  # built anew, no cache
    assert fresh.equals(phantom)
    assert phantom.name == "arch-I" and phantom.arch_type == "I"
    assert set(phantom.vessels) == {"aorta", "BCA", "LCA", "LSA"}
    assert set(phantom.targets_mm) == set(TARGETS)
    # Copies are independent: editing one leaves the next default untouched.
    again.sdf.values[:] = 0.0
    assert Phantom.default().equals(phantom)


def test_sdf_grid_spacing_dtype_and_closed(phantom):
    sdf = phantom.sdf
    assert isinstance(sdf, SDFGrid)
    assert sdf.spacing_mm <= 0.5 and sdf.values.dtype == np.float32
    v = sdf.values
    faces = [v[0], v[-1], v[:, 0], v[:, -1], v[:, :, 0], v[:, :, -1]]
    assert min(float(f.min()) for f in faces) > 1.0  # lumen closed: capped root and ends
    lo, hi = sdf.extent_mm
    blo, bhi = phantom.bounds_mm
    assert np.all(lo <= blo - 2.5) and np.all(hi >= bhi + 2.5)  # tight box with margin
    assert np.all(bhi - blo < [150.0, 260.0, 90.0])


def test_sdf_negative_on_centerlines_and_about_minus_radius(phantom):
    half_diag = 0.5 * np.sqrt(3.0) * phantom.sdf.spacing_mm
    for name, v in phantom.vessels.items():
        phi, _ = phantom.sdf.query(v.centerline_mm)
        assert np.all(phi < 0.0), name
    aorta = phantom.vessels["aorta"]
    idx = _plain_wall_samples(phantom)
    phi, _ = phantom.sdf.query(aorta.centerline_mm[idx])
    assert np.allclose(phi, -aorta.radius_mm[idx], atol=half_diag)


def test_sdf_wall_crossing_within_a_voxel_and_outward_unit_gradient(phantom):
    aorta = phantom.vessels["aorta"]
    h = phantom.sdf.spacing_mm
    for i in _plain_wall_samples(phantom):
        c, r = aorta.centerline_mm[i], aorta.radius_mm[i]
        _, n1, n2 = _frame(aorta, i)
        for ang in np.linspace(0.0, 2 * np.pi, 8, endpoint=False):
            n = np.cos(ang) * n1 + np.sin(ang) * n2
            d = np.linspace(0.0, r + 3.0, 400)
            phi, grad = phantom.sdf.query(c + d[:, None] * n)
            crossing = d[np.argmax(phi > 0.0)]
            assert abs(crossing - r) <= h, (i, ang, crossing, r)
            near = np.abs(d - r) < 1.0
            gnorm = np.linalg.norm(grad[near], axis=1)
            assert np.all(np.abs(gnorm - 1.0) < 0.1)
            assert np.all(grad[near] @ n / gnorm > 0.95)  # outward
            assert phi[-1] > 2.0  # positive away from the lumen


def test_sdf_gradient_outward_everywhere_near_the_wall(phantom):
    from scipy.spatial import cKDTree

    g = phantom.sdf
    rng = np.random.default_rng(0)
    idx = np.argwhere((g.values > -1.5) & (g.values < 0.5))  # where a wire meets the wall
    idx = idx[rng.choice(len(idx), 50_000, replace=False)]
    pts = g.origin_mm + g.spacing_mm * idx + rng.uniform(-0.25, 0.25, (len(idx), 3))
    _, grad = g.query(pts)
    gnorm = np.linalg.norm(grad, axis=1)
    assert gnorm.min() > 0.5  # no flat spots, even in the ostium fillets
    tube, away = [], []
    for v in phantom.vessels.values():
        d, j = cKDTree(v.centerline_mm).query(pts)
        tube.append(d - v.radius_mm[j])
        away.append((pts - v.centerline_mm[j]) / d[:, None])
    tube_arr = np.array(tube)
    owner = np.argmin(tube_arr, axis=0)
    two = np.sort(tube_arr, axis=0)
    clear = two[1] - two[0] > 1.5  # one vessel's wall, not a junction
    outward = np.array(away)[owner, np.arange(len(pts))]
    cos = np.sum(grad * outward, axis=1) / gnorm
    assert clear.mean() > 0.9
    assert cos[clear].min() > 0.8


def test_root_and_branch_ends_are_capped(phantom):
    for name, v in phantom.vessels.items():
        c = v.centerline_mm
        t = c[-1] - c[-2]
        t /= np.linalg.norm(t)
        inside = c[-1] + 0.5 * v.radius_mm[-1] * t
        beyond = c[-1] + (v.radius_mm[-1] + 1.0) * t
        phi, grad = phantom.sdf.query(np.array([inside, beyond]))
        assert phi[0] < 0.0 < phi[1], name
        assert grad[1] @ t > 0.9, name  # the cap pushes a wire back along the vessel


def test_sdf_positive_far_away_and_clamped(phantom):
    lo, hi = phantom.sdf.extent_mm
    phi, _ = phantom.sdf.query(
        np.array([lo + 0.5, hi - 0.5, [0.0, 60.0, 0.0]])
    )  # corners, inside the arch
    assert np.all(phi >= phantom.params["band_mm"] - 1e-6)
    assert phantom.sdf.values.max() <= phantom.params["band_mm"] + 1e-6


def test_sdf_no_jumps_anywhere(phantom):
    # The sampled field is (close to) 1-Lipschitz: a seam at a branch's box would show here.
    v = phantom.sdf.values
    for axis in range(3):
        assert np.abs(np.diff(v, axis=axis)).max() <= 1.1 * phantom.sdf.spacing_mm


def test_ostia_are_filleted(phantom):
    plain = build_lumen_sdf(phantom.vessels, smooth_k_mm=0.0)
    diff = plain.values - phantom.sdf.values
    assert diff.min() >= -1e-6  # the smooth union only adds lumen
    assert 0.2 <= diff.max() <= 0.25 + 1e-6  # by up to k / 4 at the rims
    aorta = phantom.vessels["aorta"]
    for name in ("BCA", "LCA", "LSA"):
        br = phantom.vessels[name]
        i = br.ostium_index
        n = br.centerline_mm[4] - br.centerline_mm[0]
        n /= np.linalg.norm(n)
        t, _, _ = _frame(aorta, i)
        s = np.arange(-15.0, 15.0, 0.05)
        worst = {}
        for label, grid in (("smooth", phantom.sdf), ("plain", plain)):
            angles = []
            for off in (-0.6, -0.3, 0.0):
                pts = aorta.centerline_mm[i] + (aorta.radius_mm[i] + off) * n + s[:, None] * t
                phi, g = grid.query(pts)
                u = g / np.linalg.norm(g, axis=1, keepdims=True)
                turn = np.degrees(np.arccos(np.clip(np.sum(u[1:] * u[:-1], axis=1), -1, 1)))
                near = (np.abs(phi[1:]) < 0.8) & (np.abs(phi[:-1]) < 0.8)
                angles.append(turn[near].max())
                # No value jump over a 0.05 mm step anywhere on the line.
                assert np.abs(np.diff(phi)).max() <= 1.15 * 0.05
            worst[label] = angles
        # Near the rim the normal turns gradually: <= 35 deg per 0.05 mm, and on average
        # at most two thirds of the plain min-union's crease.
        assert max(worst["smooth"]) <= 35.0, (name, worst)
        assert np.mean(worst["smooth"]) <= 0.67 * np.mean(worst["plain"]), (name, worst)


def test_targets_inside_at_set_depth(phantom):
    depth = phantom.params["target_depth_mm"]
    assert depth == 30.0
    for name in TARGETS:
        v = phantom.vessels[name]
        target = phantom.targets_mm[name]
        phi, _ = phantom.sdf.query(target)
        assert phi[0] < -0.7 * v.radius_mm.min()
        j = int(np.argmin(np.linalg.norm(v.centerline_mm - target, axis=1)))
        assert np.linalg.norm(v.centerline_mm[j] - target) < 0.3  # on the centerline
        s = v.arclength_mm
        assert s[j] - s[v.wall_index] == pytest.approx(depth, abs=0.5)
    shallow = Phantom.default(target_depth_mm=20.0)
    for name in TARGETS:
        v = shallow.vessels[name]
        j = int(np.argmin(np.linalg.norm(v.centerline_mm - shallow.targets_mm[name], axis=1)))
        assert v.arclength_mm[j] - v.arclength_mm[v.wall_index] == pytest.approx(20.0, abs=0.5)


def test_start_pose_inside_descending_aorta(phantom):
    aorta = phantom.vessels["aorta"]
    phi, _ = phantom.sdf.query(phantom.start_position_mm)
    assert phi[0] < -0.8 * aorta.radius_mm[0]
    assert phantom.start_direction @ [0.0, 1.0, 0.0] > 0.99  # cranial
    assert np.linalg.norm(phantom.start_direction) == pytest.approx(1.0)
    d = np.linalg.norm(aorta.centerline_mm - phantom.start_position_mm, axis=1)
    assert d.min() < 0.01 and 2.0 <= aorta.arclength_mm[int(np.argmin(d))] <= 10.0
    assert phantom.start_position_mm[0] > 0  # descending aorta on the image right


@pytest.mark.parametrize("target", TARGETS)
def test_centerline_path_start_to_target_inside_lumen(phantom, target):
    path = phantom.centerline_path(target)
    assert np.allclose(path[0], phantom.start_position_mm)
    assert np.allclose(path[-1], phantom.targets_mm[target])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert np.all(steps <= 1.0 + 1e-9) and np.all(steps[:-1] >= 0.95)
    phi, _ = phantom.sdf.query(path)
    assert phi.max() < -2.0  # well inside the lumen all the way
    branch = phantom.vessels[target]
    d_end = np.linalg.norm(branch.centerline_mm[branch.wall_index] - path, axis=1)
    assert d_end.min() < 0.6  # passes through the ostium


def test_bovine_path_goes_through_the_shared_ostium():
    p = Phantom.named("bovine")
    assert p.arch_type == "bovine" and p.vessels["LCA"].parent == "aorta"
    path = p.centerline_path("LCA")
    lca, bca = p.vessels["LCA"], p.vessels["BCA"]
    # Through the LCA's half of the common ostium, inside the lumen all the way.
    assert np.linalg.norm(lca.centerline_mm[lca.wall_index] - path, axis=1).min() < 0.6
    assert p.sdf.query(path)[0].max() < -1.5
    # The common ostium: where the LCA crosses the aortic wall, its tube overlaps the BCA's.
    d = np.linalg.norm(bca.centerline_mm - lca.centerline_mm[lca.wall_index], axis=1)
    assert d.min() < bca.radius_mm[int(np.argmin(d))] + lca.radius_mm[lca.wall_index]


def test_save_load_round_trip(phantom, tmp_path):
    written = phantom.save(tmp_path / "arch")
    assert written.suffix == ".npz" and written.exists()
    loaded = Phantom.load(written)
    assert loaded.equals(phantom)
    assert loaded.anatomy == phantom.anatomy
    assert loaded.arch_type == phantom.arch_type


def test_random_phantom_reproducible_and_valid():
    a = Phantom.random(11, "III")
    assert a.equals(Phantom.random(11, "III"))
    assert draw_params(12, "III").to_dict() != a.params
    assert a.arch_type == "III" and a.params["seed"] == 11
    lo, hi = a.sdf.extent_mm
    for v in a.vessels.values():
        assert np.all(v.centerline_mm - v.radius_mm[:, None] > lo)
        assert np.all(v.centerline_mm + v.radius_mm[:, None] < hi)
        assert np.all(a.sdf.query(v.centerline_mm)[0] < 0.0)
    for target in TARGETS:
        assert a.sdf.query(a.centerline_path(target))[0].max() < -1.0


def test_unknown_names_rejected(phantom):
    with pytest.raises(ValueError, match="unknown phantom"):
        Phantom.named("arch-IV")
    with pytest.raises(ValueError, match="arch_type"):
        Phantom.random(0, "IV")
    with pytest.raises(ValueError, match="target"):
        phantom.centerline_path("aorta")


@pytest.mark.slow
def test_thirty_random_phantoms_full_build():
    for seed in range(30):
        p = Phantom.random(seed)
        v = p.sdf.values
        assert (
            min(float(f.min()) for f in (v[0], v[-1], v[:, 0], v[:, -1], v[:, :, 0], v[:, :, -1]))
            > 1.0
        )
        for target in TARGETS:
            assert p.sdf.query(p.centerline_path(target))[0].max() < -1.0, (seed, target)
        assert p.sdf.query(p.start_position_mm)[0][0] < -5.0
