"""Statistics over training seeds: each run's test mean is one sample; mean, std, 95% interval."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from kvd.evaluation.metrics import METRIC_NAMES

#: Metrics bounded to a range: their interval is clipped to it.
BOUNDS = {"sr_pct": (0.0, 100.0)}


@dataclass(frozen=True)
class SeedStat:
    """One metric of one (target, variant) over seeds.

    Attributes:
        mean: Mean of the per-seed values.
        std: Sample standard deviation (ddof 1); NaN with one seed.
        ci95: Student-t 95% interval of the mean (n - 1 degrees of freedom), clipped to the
            metric's range (SR: 0-100); NaN with one seed.
        n: Seeds with a value.
        values: The per-seed values, in seed order.
    """

    mean: float
    std: float
    ci95: tuple[float, float]
    n: int
    values: tuple[float, ...]

    def as_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean,
            "std": self.std,
            "ci95_low": self.ci95[0],
            "ci95_high": self.ci95[1],
            "n": self.n,
            "values": list(self.values),
        }


def seed_stat(
    values: Iterable[float | None], bounds: tuple[float, float] | None = None
) -> SeedStat:
    """Mean, std (ddof 1) and t-interval of the finite ``values`` (None/NaN are left out)."""
    from scipy import stats

    xs = tuple(float(v) for v in values if v is not None and math.isfinite(float(v)))
    nan = float("nan")
    n = len(xs)
    if n == 0:
        return SeedStat(nan, nan, (nan, nan), 0, ())
    mean = sum(xs) / n
    if n == 1:
        return SeedStat(mean, nan, (nan, nan), 1, xs)
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1))
    half = float(stats.t.ppf(0.975, n - 1)) * std / math.sqrt(n)
    lo, hi = mean - half, mean + half
    if bounds is not None:
        lo, hi = max(lo, bounds[0]), min(hi, bounds[1])
    return SeedStat(mean, std, (lo, hi), n, xs)


def aggregate_seeds(
    per_seed: Mapping[int, Mapping[str, Mapping[str, Mapping[str, Any]]]],
    keys: Iterable[str] | None = None,
) -> dict[str, dict[str, dict[str, Any]]]:
    """``{target: {variant: {"seeds": [...], "metrics": {key: SeedStat}}}}`` from
    ``{seed: {target: {variant: summary}}}`` (summaries of :func:`kvd.evaluation.summarize`).

    A cell's sample is the test mean of each seed that has the cell; targets and variants keep
    the order they first appear in.
    """
    names = tuple(keys) if keys is not None else tuple(METRIC_NAMES)
    cells: dict[str, dict[str, list[tuple[int, Mapping[str, Any]]]]] = {}
    for seed in sorted(per_seed):
        for target, targets in per_seed[seed].items():
            for variant, summary in targets.items():
                cells.setdefault(target, {}).setdefault(variant, []).append((seed, summary))
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for target, variants in cells.items():
        for variant, runs in variants.items():
            metrics = {
                key: seed_stat(
                    (s["metrics"].get(key, {}).get("mean") for _, s in runs), BOUNDS.get(key)
                )
                for key in names
            }
            episodes = sorted({int(s["n_episodes"]) for _, s in runs if s.get("n_episodes")})
            out.setdefault(target, {})[variant] = {
                "seeds": [seed for seed, _ in runs],
                "n_episodes": episodes,
                "metrics": metrics,
            }
    return out


def means(
    agg: Mapping[str, Mapping[str, Mapping[str, Any]]],
) -> dict[str, dict[str, dict[str, Any]]]:
    """The aggregate as summaries (``{"metrics": {key: {"mean": m}}}``) of the seed means."""
    return {
        t: {
            v: {"metrics": {k: {"mean": st.mean} for k, st in cell["metrics"].items()}}
            for v, cell in rows.items()
        }
        for t, rows in agg.items()
    }
