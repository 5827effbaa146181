"""The guidewire model against analytic and classic references (``kvd.sim.reference_cases``).

Prints ``key: value`` lines: the Euler-Bernoulli cantilever, the Coulomb threshold on a tilted
wall (found by bisection on the tilt), the capstan equation at 90 and 180 deg of wrap, the
resting contact force and the arch-roof push on ``arch-I`` at penalty stiffnesses 20, 100 and
1000 N/mm, and the overlap of a prolapsed tip loop with and without self-contact.
Run by hand: ``python -m benchmarks.physics_reference``.
"""

from __future__ import annotations

import argparse
import math
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def coulomb_threshold_deg(mu: float, slip_mm: float = 1.0, steps: int = 9) -> float:
    """Smallest tilt (deg) at which the wire slides more than ``slip_mm`` (bisection)."""
    from kvd.sim import reference_cases as rc

    lo, hi = 0.0, 2.0 * math.degrees(math.atan(mu))
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        if rc.coulomb_incline(mid, mu=mu).slip_mm > slip_mm:
            hi = mid
        else:
            lo = mid
    return 0.5 * (lo + hi)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--mu", type=float, default=0.2, help="friction of the friction cases")
    args = parser.parse_args()

    import numpy as np

    from kvd.phantom import Phantom
    from kvd.sim import reference_cases as rc

    t0 = time.perf_counter()
    cant = rc.cantilever()
    print(f"cantilever_deflection_mm: {cant.deflection_mm:.5f}")
    print(f"cantilever_analytic_mm: {cant.analytic_mm:.5f}")
    print(f"cantilever_rel_err: {cant.rel_err:.5f}")
    theta_c = coulomb_threshold_deg(args.mu)
    analytic = math.degrees(math.atan(args.mu))
    print(f"coulomb_threshold_deg: {theta_c:.3f}")
    print(f"coulomb_threshold_analytic_deg: {analytic:.3f}")
    print(f"coulomb_threshold_rel_err: {abs(theta_c - analytic) / analytic:.4f}")
    for wrap in (90, 180):
        cap = rc.capstan(float(wrap), mu=args.mu)
        expected = math.exp(args.mu * math.radians(wrap))
        print(f"capstan_ratio_{wrap}: {cap.ratio:.4f}")
        print(f"capstan_analytic_{wrap}: {expected:.4f}")
        print(f"capstan_rel_err_{wrap}: {abs(cap.ratio - expected) / expected:.4f}")
    phantom = Phantom.default()
    roofs = {}
    for kc in (20, 100, 1000):
        print(f"resting_contact_force_n_kc{kc}: {rc.resting_contact_force(float(kc)):.5f}")
        roofs[kc] = rc.roof_push(phantom, float(kc), pushes=12)
        print(f"roof_normal_force_n_kc{kc}: {roofs[kc].distal_normal_force_n:.4f}")
        print(f"roof_push_vessel_kc{kc}: {roofs[kc].vessel}")
    for kc in (20, 1000):
        dev = float(np.abs(roofs[kc].tip_path_mm - roofs[100].tip_path_mm).max())
        print(f"roof_tip_path_dev_mm_kc{kc}_vs_kc100: {dev:.3f}")
    print(f"self_penetration_mm: {rc.prolapse(self_contact=True, pushes=10):.4f}")
    print(
        f"self_penetration_mm_without_self_contact: {rc.prolapse(self_contact=False, pushes=10):.4f}"
    )
    print(f"wall_s: {time.perf_counter() - t0:.1f}")


if __name__ == "__main__":
    main()
