"""Tests of the parametric arch geometry: anatomy of the named trees, arch types, random draws."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from kvd.phantom import ARCH_TYPES, ArchParams, Vessel
from kvd.phantom.geometry import (
    BOVINE_FORK_MAX_MM,
    GAP_BCA_LCA_BOVINE_RANGE_MM,
    GAP_BCA_LCA_RANGE_MM,
    GAP_LCA_LSA_RANGE_MM,
    NAMED_PARAMS,
    build_vessels,
    fork_height_mm,
)
from kvd.phantom.phantom import classify_arch, draw_params, validate_tree


def _diameter_at(vessel, s_mm: float) -> float:
    s = vessel.arclength_mm
    return 2.0 * float(np.interp(s_mm, s, vessel.radius_mm))


def _bca_height_mm(vessels) -> float:
    """Independent measure: top of the aortic tube minus the BCA centerline's wall crossing."""
    aorta = vessels["aorta"]
    apex = np.max(aorta.centerline_mm[:, 1] + aorta.radius_mm)
    bca = vessels["BCA"]
    return float(apex - bca.centerline_mm[bca.wall_index, 1])


def test_default_diameters_in_anatomical_ranges():
    p = NAMED_PARAMS["arch-I"]
    vessels, info = build_vessels(p)
    aorta = vessels["aorta"]
    s_arch0, s_arch1 = info["arch_start_mm"], info["arch_end_mm"]
    assert 23.0 <= _diameter_at(aorta, 0.5 * s_arch0) <= 25.0  # descending
    assert 26.0 <= _diameter_at(aorta, 0.5 * (s_arch0 + s_arch1)) <= 29.0  # arch apex region
    s_asc_mid = s_arch1 + 0.5 * (aorta.arclength_mm[-1] - s_arch1)
    assert 30.0 <= _diameter_at(aorta, s_asc_mid) <= 34.0  # ascending
    for name, (lo, hi) in {"BCA": (11.0, 13.0), "LCA": (7.0, 9.0), "LSA": (9.0, 11.0)}.items():
        v = vessels[name]
        s_wall = v.arclength_mm[v.wall_index]
        assert lo <= _diameter_at(v, s_wall + 15.0) <= hi, name
        length = v.arclength_mm[-1] - s_wall
        assert 40.0 <= length <= 60.0, (name, length)
    # The visible descending aorta below the arch.
    assert 80.0 <= s_arch0 <= 120.0


def test_default_tree_structure_and_ostium_gaps():
    vessels, info = build_vessels(NAMED_PARAMS["arch-I"])
    assert list(vessels) == ["aorta", "BCA", "LCA", "LSA"]
    assert vessels["aorta"].parent is None
    for name in ("BCA", "LCA", "LSA"):
        v = vessels[name]
        assert v.parent == "aorta"
        # A branch starts on its parent's centerline.
        assert np.allclose(v.centerline_mm[0], vessels["aorta"].centerline_mm[v.ostium_index])
        assert np.max(np.linalg.norm(np.diff(v.centerline_mm, axis=0), axis=1)) <= 0.5 + 1e-9
    # Order along the arch from the access side: LSA, LCA, BCA.
    idx = [vessels[n].ostium_index for n in ("LSA", "LCA", "BCA")]
    assert idx == sorted(idx)
    assert GAP_BCA_LCA_RANGE_MM[0] <= info["gap_bca_lca_mm"] <= GAP_BCA_LCA_RANGE_MM[1]
    assert GAP_LCA_LSA_RANGE_MM[0] <= info["gap_lca_lsa_mm"] <= GAP_LCA_LSA_RANGE_MM[1]
    # Branches leave the cranial side and run cranially; BCA toward the image left-up.
    for name in ("BCA", "LCA", "LSA"):
        d = vessels[name].centerline_mm[-1] - vessels[name].centerline_mm[vessels[name].wall_index]
        assert d[1] > 0.8 * np.linalg.norm(d), name
    bca = vessels["BCA"]
    assert bca.centerline_mm[-1, 0] < bca.centerline_mm[bca.wall_index, 0]


def test_arch_is_out_of_plane():
    vessels, _ = build_vessels(NAMED_PARAMS["arch-I"])
    c = vessels["aorta"].centerline_mm
    # Ascending (root end) anterior of the descending (access end) by the arch depth.
    assert c[-1, 2] - c[0, 2] == pytest.approx(NAMED_PARAMS["arch-I"].arch_depth_mm)
    assert c[0, 0] > 0 > c[-1, 0]  # descending on the image right, ascending on the left


@pytest.mark.parametrize("name", ["arch-I", "arch-II", "arch-III"])
def test_named_arch_types_follow_bca_height_rule(name):
    p = NAMED_PARAMS[name]
    vessels, info = build_vessels(p)
    height = _bca_height_mm(vessels) / p.lca_diameter_mm
    assert classify_arch(height) == p.arch_type == name.split("-")[1]
    assert info["bca_height_lca_diameters"] == pytest.approx(height, abs=0.1)
    assert validate_tree(vessels, p, info) == []


def test_bovine_lca_shares_the_bca_ostium():
    p = NAMED_PARAMS["bovine"]
    vessels, info = build_vessels(p)
    lca, bca = vessels["LCA"], vessels["BCA"]
    assert lca.parent == "aorta" and bca.parent == "aorta"
    # One common ostium: the two ostia overlap on the aortic wall, and the carina between
    # the two branches lies within the first centimetre past it.
    assert GAP_BCA_LCA_BOVINE_RANGE_MM[0] <= info["gap_bca_lca_mm"] <= 0.0
    assert 0.0 <= info["bovine_fork_mm"] <= BOVINE_FORK_MAX_MM
    walls = [v.centerline_mm[v.wall_index] for v in (lca, bca)]
    assert (
        np.linalg.norm(walls[0] - walls[1])
        < lca.radius_mm[lca.wall_index] + bca.radius_mm[bca.wall_index]
    )
    assert validate_tree(vessels, p, info) == []


def test_fork_height_of_two_tubes():
    # Two straight tubes from one point, 30 deg apart, radius 2 mm: apart (4 mm between
    # the centerlines) once 2 * s * sin(15 deg) > 4, i.e. s > 7.7 mm from the common point.
    s = np.arange(0.0, 30.0, 0.5)[:, None]
    up = np.array([0.0, 1.0, 0.0])
    side = np.array([math.sin(math.radians(30.0)), math.cos(math.radians(30.0)), 0.0])
    a = Vessel("LCA", s * side, np.full(len(s), 2.0), "aorta", 0, 4)
    b = Vessel("BCA", s * up, np.full(len(s), 2.0), "aorta", 0, 4)
    # The nearest sample of the other tube, not the foot of the perpendicular: a little
    # later than the exact 7.7 mm, and counted from the wall index (2 mm).
    assert 7.7 - 2.0 <= fork_height_mm(a, b) <= 8.5 - 2.0


def test_random_draw_reproducible_and_seeds_differ():
    a, b, c = draw_params(7), draw_params(7), draw_params(8)
    assert a == b
    assert a != c
    va, _ = build_vessels(a)
    vb, _ = build_vessels(b)
    assert all(va[k].equals(vb[k]) for k in va)


def test_thirty_random_trees_valid():
    types = set()
    for seed in range(30):
        p = draw_params(seed)
        vessels, info = build_vessels(p)
        assert validate_tree(vessels, p, info) == [], seed
        assert classify_arch(_bca_height_mm(vessels) / p.lca_diameter_mm) == p.arch_type, seed
        if p.bovine:
            assert info["bovine_fork_mm"] <= BOVINE_FORK_MAX_MM, seed
            assert info["gap_bca_lca_mm"] <= GAP_BCA_LCA_BOVINE_RANGE_MM[1], seed
            types.add("bovine")
        else:
            assert GAP_BCA_LCA_RANGE_MM[0] <= info["gap_bca_lca_mm"] <= GAP_BCA_LCA_RANGE_MM[1]
            assert GAP_LCA_LSA_RANGE_MM[0] <= info["gap_lca_lsa_mm"] <= GAP_LCA_LSA_RANGE_MM[1]
            types.add(p.arch_type)
        for name in ("BCA", "LCA", "LSA"):
            v = vessels[name]
            assert 40.0 <= v.arclength_mm[-1] - v.arclength_mm[v.wall_index] <= 60.0
    assert types == set(ARCH_TYPES)  # 30 draws see every type


@pytest.mark.parametrize("arch_type", ARCH_TYPES)
def test_random_draw_respects_requested_type(arch_type):
    p = draw_params(3, arch_type)
    assert p.bovine == (arch_type == "bovine")
    if arch_type != "bovine":
        assert p.arch_type == arch_type


def test_validation_rejects_crossing_branches():
    # Tilt the BCA hard to the image right, across the LCA.
    p = replace(NAMED_PARAMS["arch-I"], bca_tilt_deg=-55.0, bca_elevation_deg=-5.0)
    vessels, info = build_vessels(p)
    problems = validate_tree(vessels, p, info)
    assert any("BCA and LCA" in q for q in problems), problems


def test_validation_rejects_wrong_type_and_gap():
    p = replace(NAMED_PARAMS["arch-I"], bca_height_mm=14.0, gap_bca_lca_mm=2.0)
    vessels, _ = build_vessels(p)
    problems = validate_tree(vessels, p)  # anatomy re-measured from the tree
    assert any("not type I" in q for q in problems), problems
    assert any("gap_bca_lca_mm" in q for q in problems), problems


@pytest.mark.parametrize(
    ("field", "value"),
    [("arch_width_mm", 5.0), ("lca_diameter_mm", -1.0), ("spacing_mm", 1.0), ("arch_type", "IV")],
)
def test_params_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ArchParams(**{field: value})


def test_params_dict_round_trip():
    p = NAMED_PARAMS["arch-III"]
    assert ArchParams.from_dict(p.to_dict()) == p
    with pytest.raises(ValueError, match="unknown"):
        ArchParams.from_dict({**p.to_dict(), "bogus": 1})
