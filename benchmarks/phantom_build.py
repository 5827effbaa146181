"""Phantom build time and memory: named and random aortic arches (one core)."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from kvd.phantom import Phantom
from kvd.phantom.geometry import NAMED_PARAMS, build_vessels
from kvd.phantom.lumen import build_lumen_sdf
from kvd.phantom.phantom import draw_params


def main(n_random: int = 10) -> None:
    Phantom.from_params(NAMED_PARAMS["arch-I"])  # numba compile / cache load
    tree_s, sdf_s, total_s, cpu_s, mbytes = [], [], [], [], []
    for seed in range(n_random):
        c0 = time.process_time()
        t0 = time.perf_counter()
        params = draw_params(seed)  # includes drawing, building and validating the tree
        t1 = time.perf_counter()
        vessels, _ = build_vessels(params)
        t2 = time.perf_counter()
        sdf = build_lumen_sdf(
            vessels, params.spacing_mm, params.margin_mm, params.band_mm, params.smooth_k_mm
        )
        t3 = time.perf_counter()
        cpu_s.append(time.process_time() - c0)
        tree_s.append(t2 - t1)
        sdf_s.append(t3 - t2)
        total_s.append((t1 - t0) + (t3 - t2))
        mbytes.append(sdf.values.nbytes / 2**20)
    t0 = time.perf_counter()
    default = Phantom.from_params(NAMED_PARAMS["arch-I"])
    default_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        path = default.save(Path(tmp) / "arch-I.npz")
        save_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        Phantom.load(path)
        load_s = time.perf_counter() - t0
        file_mb = path.stat().st_size / 2**20
    print(f"default_build_s: {default_s:.3f}")
    print(f"default_sdf_shape: {'x'.join(map(str, default.sdf.values.shape))}")
    print(f"default_sdf_mib: {default.sdf.values.nbytes / 2**20:.1f}")
    print(f"random_n: {n_random}")
    print(f"random_draw_validate_build_s_median: {statistics.median(total_s):.3f}")
    print(f"random_total_s_max: {max(total_s):.3f}")
    # CPU time of the same work (it includes one extra tree build); robust to a busy machine.
    print(f"random_cpu_s_median: {statistics.median(cpu_s):.3f}")
    print(f"random_tree_s_median: {statistics.median(tree_s):.4f}")
    print(f"random_sdf_s_median: {statistics.median(sdf_s):.3f}")
    print(f"random_sdf_mib_median: {statistics.median(mbytes):.1f}")
    print(f"random_sdf_mib_max: {max(mbytes):.1f}")
    print(f"save_s: {save_s:.3f}")
    print(f"load_s: {load_s:.3f}")
    print(f"file_mib: {file_mb:.2f}")


if __name__ == "__main__":
    main()
