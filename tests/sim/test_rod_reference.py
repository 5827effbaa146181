"""The guidewire model against analytic and classic references (``kvd.sim.reference_cases``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kvd.sim import reference_cases as rc
from kvd.sim.rod import Guidewire, RodConfig


def test_cantilever_matches_euler_bernoulli() -> None:
    res = rc.cantilever()
    assert res.converged
    assert res.rel_err < 0.02, res  # PL^3 / 3EI


@pytest.mark.parametrize(("factor", "slides"), [(0.9, False), (1.1, True)])
def test_coulomb_threshold_on_a_tilted_wall(factor: float, slides: bool) -> None:
    mu = 0.2
    res = rc.coulomb_incline(factor * math.degrees(math.atan(mu)), mu=mu)
    assert res.converged
    if slides:
        assert res.slip_mm > 1.0, res
    else:
        # Held by static friction: within the friction smoothing length, no creep.
        assert abs(res.slip_mm) < RodConfig().friction_smoothing_mm * 1.5, res


@pytest.mark.parametrize("wrap_deg", [90.0, 180.0])
def test_capstan_equation(wrap_deg: float) -> None:
    mu = 0.2
    res = rc.capstan(wrap_deg, mu=mu)
    assert res.converged
    expected = math.exp(mu * math.radians(wrap_deg))
    assert abs(res.ratio - expected) / expected < 0.10, (res.ratio, expected)
    # Without friction the pull equals the load.
    assert abs(rc.capstan(wrap_deg, mu=0.0).ratio - 1.0) < 0.05


def test_resting_contact_force_does_not_depend_on_the_penalty() -> None:
    forces = [rc.resting_contact_force(kc) for kc in (20.0, 100.0, 1000.0)]
    assert forces[1] > 0.01  # the shaft really presses on the wall
    assert max(forces) / min(forces) - 1.0 < 0.05, forces


@pytest.fixture(scope="module")
def default_phantom():  # type: ignore[no-untyped-def]
    from kvd.phantom import Phantom

    return Phantom.default()


def test_roof_push_is_the_same_for_any_penalty(default_phantom) -> None:  # type: ignore[no-untyped-def]
    runs = {kc: rc.roof_push(default_phantom, kc, pushes=12) for kc in (20.0, 100.0, 1000.0)}
    for kc, res in runs.items():
        assert res.vessel == runs[100.0].vessel, (kc, res.vessel)
        assert np.abs(res.tip_path_mm - runs[100.0].tip_path_mm).max() < 1.0, kc
        # A physical contact force, not the ~1 N of an unconverged penalty.
        assert res.distal_normal_force_n < 0.05, (kc, res.distal_normal_force_n)


def test_self_contact_keeps_a_prolapsed_loop_out_of_the_shaft() -> None:
    without = rc.prolapse(self_contact=False, pushes=10)
    with_contact = rc.prolapse(self_contact=True, pushes=10)
    assert without > 0.1  # the case does fold the tip through the shaft without it
    assert with_contact < 0.5 * without and with_contact < 0.1, (with_contact, without)


def test_nonconvergence_is_reported() -> None:
    rod = Guidewire(rc.straight_tube(3.0, 120.0), np.zeros(3), rc.UP, RodConfig(max_iterations=1))
    res = rod.step(10.0, 45.0)
    assert res.nonconverged_increments > 0 and not res.converged
    assert len(res.increment_iterations) == res.n_increments
    good = Guidewire(rc.straight_tube(3.0, 120.0), np.zeros(3), rc.UP).step(10.0, 45.0)
    assert good.converged and good.max_residual_n < RodConfig().force_tolerance_n


def test_external_forces_are_validated() -> None:
    rod = Guidewire(rc.straight_tube(10.0, 60.0), np.zeros(3), rc.UP)
    with pytest.raises(ValueError, match="shape"):
        rod.set_external_forces(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="finite"):
        rod.set_external_forces(np.array([[np.nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="max_iterations"):
        rod.settle(max_iterations=0)


def test_numba_cache_guard_drops_stale_caches(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from kvd.sim import _numba_cache

    src_dir = tmp_path / "kvd"
    (src_dir / "phantom").mkdir(parents=True)
    (src_dir / "sim" / "__pycache__").mkdir(parents=True)
    files = [src_dir / "phantom" / "sdf.py", src_dir / "sim" / "_rod_energy.py"]
    files.append(src_dir / "sim" / "_rod_kernels.py")
    for f in files:
        f.write_text("x = 1\n")
    monkeypatch.setattr(_numba_cache, "_sources", lambda: files)
    cached = src_dir / "sim" / "__pycache__" / "_rod_kernels.step_kernel-1.py311.nbi"
    cached.write_text("stale")
    assert _numba_cache.check()  # first time: no stamp, caches dropped
    assert not cached.exists()
    cached.write_text("fresh")
    assert not _numba_cache.check()  # sources unchanged: kept
    assert cached.exists()
    files[1].write_text("x = 2\n")  # a callee changed
    assert _numba_cache.check() and not cached.exists()
