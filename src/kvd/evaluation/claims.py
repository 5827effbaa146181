"""The paper's ordering claims about Table I, checked on reproduced results, per seed and overall.

What the paper says of its ablation ("Results"), as comparisons of test means within a target:

1. the baseline has the lowest SR (below every PC variant);
2. every PC variant (pc, pc+eo, pc+pnr, kvd) reaches 100% SR;
3. EO shortens episodes and movement (pc -> pc+eo and pc+pnr -> kvd: lower episode length
   and lower movement distance);
4. PNR raises the boundary distance and lowers retraction (pc -> pc+pnr and pc+eo -> kvd:
   higher boundary distance in px, lower retracement distance);
5. KVD is best or near best: within 5 points of the best SR and within 5% of the best value
   (at least 0.5 of the unit) on a majority (3 of 5) of SR, episode length, movement,
   boundary distance and retraction (the baseline is left out of retraction: the paper's
   baseline moves forward only).

Comparisons are strict. Checked on the paper's own Table I, all hold except claim 4 on BCA
(pc+pnr's boundary distance 46.1 px is below pc's 49.8 px).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from kvd.config import PAPER_VARIANTS, VARIANTS

#: The paper's variants with the pre-trained CNN (all but the baseline).
PC_VARIANTS = tuple(v for v in PAPER_VARIANTS if VARIANTS[v].pretrained_cnn)
CLAIMS: dict[str, str] = {
    "baseline_lowest_sr": "Baseline has the lowest SR",
    "pc_all_100": "Every PC variant at 100% SR",
    "eo_shortens": "EO shortens episodes and movement",
    "pnr_boundary_retraction": "PNR raises boundary distance, lowers retraction",
    "kvd_best": "KVD best or near best",
}
_LABEL = {
    "sr_pct": ("SR", "%", 0),
    "episode_length": ("length", "", 1),
    "movement_distance_mm": ("movement", " mm", 1),
    "boundary_distance_px": ("boundary", " px", 1),
    "retracement_distance_mm": ("retraction", " mm", 1),
}
_HIGHER = {"sr_pct": True, "boundary_distance_px": True}
SR_TOLERANCE_PCT = 5.0
RELATIVE_TOLERANCE = 0.05
ABSOLUTE_TOLERANCE = 0.5


@dataclass(frozen=True)
class Comparison:
    """One comparison of a claim: its text with the values, and whether it holds (None: a
    value is missing)."""

    text: str
    holds: bool | None


@dataclass(frozen=True)
class ClaimResult:
    """One claim on one target."""

    claim: str
    target: str
    comparisons: tuple[Comparison, ...]
    holds: bool | None


Means = Mapping[str, Mapping[str, float | None]]  # {variant: {metric: mean}}


def _value(m: Means, variant: str, key: str) -> float | None:
    v = m.get(variant, {}).get(key)
    return None if v is None or not math.isfinite(v) else float(v)


def _fmt(key: str, v: float | None) -> str:
    _, unit, digits = _LABEL[key]
    return "-" if v is None else f"{v:.{digits}f}{unit}"


def _compare(m: Means, a: str, b: str, key: str, higher: bool) -> Comparison:
    """``b`` beats ``a`` on ``key`` (higher or lower)."""
    va, vb = _value(m, a, key), _value(m, b, key)
    text = f"{a} -> {b} {_LABEL[key][0]} {_fmt(key, va)} -> {_fmt(key, vb)}"
    if va is None or vb is None:
        return Comparison(text, None)
    ok = vb > va if higher else vb < va
    return Comparison(text + (" ✓" if ok else " ✗"), ok)


def _all(comps: list[Comparison]) -> bool | None:
    """False when a comparison fails, None when one cannot be made (and none fails)."""
    if any(c.holds is False for c in comps):
        return False
    if not comps or any(c.holds is None for c in comps):
        return None
    return True


def _near_best(m: Means, key: str) -> Comparison:
    pool = [v for v in PAPER_VARIANTS if not (key == "retracement_distance_mm" and v == "baseline")]
    vals = {v: _value(m, v, key) for v in pool if v in m}
    mine = vals.get("kvd")
    others = [x for x in vals.values() if x is not None]
    name = _LABEL[key][0]
    if mine is None or len(others) < 2:  # kvd alone: nothing to be best among
        return Comparison(f"kvd {name} -", None)
    higher = _HIGHER.get(key, False)
    best = max(others) if higher else min(others)
    if key == "sr_pct":
        tol = SR_TOLERANCE_PCT
    else:
        tol = max(RELATIVE_TOLERANCE * abs(best), ABSOLUTE_TOLERANCE)
    ok = (best - mine <= tol) if higher else (mine - best <= tol)
    word = "best" if mine == best else ("near best" if ok else "not near best")
    return Comparison(
        f"kvd {name} {_fmt(key, mine)} ({word}: {_fmt(key, best)}) {'✓' if ok else '✗'}", ok
    )


def check_target(m: Means, target: str) -> list[ClaimResult]:
    """Every claim on one target's means ``{variant: {metric: mean}}``."""
    out = []
    comps = [_compare(m, "baseline", v, "sr_pct", True) for v in PC_VARIANTS if v in m]
    if "baseline" not in m:
        comps = []
    out.append(ClaimResult("baseline_lowest_sr", target, tuple(comps), _all(comps)))
    comps = []
    for v in PC_VARIANTS:
        sr = _value(m, v, "sr_pct") if v in m else None
        ok = None if sr is None else sr >= 100.0 - 1e-9
        mark = {True: " ✓", False: " ✗", None: ""}[ok]
        comps.append(Comparison(f"{v} SR {_fmt('sr_pct', sr)}{mark}", ok))
    out.append(ClaimResult("pc_all_100", target, tuple(comps), _all(comps)))
    comps = [
        _compare(m, a, b, key, False)
        for a, b in (("pc", "pc+eo"), ("pc+pnr", "kvd"))
        for key in ("episode_length", "movement_distance_mm")
    ]
    out.append(ClaimResult("eo_shortens", target, tuple(comps), _all(comps)))
    comps = [
        _compare(m, a, b, key, key == "boundary_distance_px")
        for a, b in (("pc", "pc+pnr"), ("pc+eo", "kvd"))
        for key in ("boundary_distance_px", "retracement_distance_mm")
    ]
    out.append(ClaimResult("pnr_boundary_retraction", target, tuple(comps), _all(comps)))
    comps = [_near_best(m, key) for key in _LABEL]
    passed = sum(c.holds is True for c in comps)
    unknown = sum(c.holds is None for c in comps)
    holds: bool | None = None
    if comps[0].holds is False or passed + unknown < 3:  # SR must be near best, and 3 of 5
        holds = False
    elif comps[0].holds is True and passed >= 3:
        holds = True
    out.append(ClaimResult("kvd_best", target, tuple(comps), holds))
    return out


def means_of(results: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> dict[str, Means]:
    """``{target: {variant: {metric: mean}}}`` of ``{target: {variant: summary}}``."""
    return {
        t: {v: {k: st.get("mean") for k, st in s["metrics"].items()} for v, s in rows.items()}
        for t, rows in results.items()
    }


def check_claims(means: Mapping[str, Means]) -> dict[str, list[ClaimResult]]:
    """Every claim on every target of ``{target: {variant: {metric: mean}}}``."""
    return {t: check_target(m, t) for t, m in means.items()}


def _mark(h: bool | None) -> str:
    return {True: "✓", False: "✗", None: "–"}[h]


def claims_section(
    per_seed: Mapping[int, Mapping[str, Means]], overall: Mapping[str, Means] | None = None
) -> tuple[str, dict[str, Any]]:
    """The markdown section on the claims, and the same as JSON-ready data.

    Args:
        per_seed: ``{seed: {target: {variant: {metric: mean}}}}``.
        overall: The means over seeds (None with a single seed: that seed is the overall).
    """
    seeds = sorted(per_seed)
    by_seed = {s: check_claims(per_seed[s]) for s in seeds}
    over = check_claims(overall) if overall is not None else by_seed[seeds[0]]
    targets = list(over)
    lines = [
        "## The paper's ordering claims",
        "",
        "✓ holds, ✗ does not, – cannot be checked (a variant is missing). "
        + (
            "'mean': on the means over seeds; 'seeds k/n': holds on k of the n seeds alone."
            if overall is not None
            else f"One seed ({seeds[0]}): no spread over seeds to tell noise from order."
        ),
        "",
        "| Claim | " + " | ".join(targets) + " |",
        "|---|" + "---|" * len(targets),
    ]
    data: dict[str, Any] = {"seeds": seeds, "claims": {}}
    for i, (cid, title) in enumerate(CLAIMS.items()):
        cells = []
        for t in targets:
            h = over[t][i].holds
            cell = f"{_mark(h)}" if overall is None else f"mean {_mark(h)}"
            per = [by_seed[s][t][i].holds for s in seeds if t in by_seed[s]]
            if overall is not None:
                known = [p for p in per if p is not None]
                failing = [str(s) for s, p in zip(seeds, per, strict=False) if p is False]
                cell += f", seeds {sum(bool(p) for p in known)}/{len(per)}"
                if failing and len(failing) < len(per):
                    cell += f" (not {', '.join(failing)})"
            cells.append(cell)
            data["claims"].setdefault(cid, {})[t] = {
                "holds": h,
                "per_seed": {str(s): by_seed[s][t][i].holds for s in seeds if t in by_seed[s]},
                "comparisons": [c.text for c in over[t][i].comparisons],
            }
        lines.append(f"| {i + 1}. {title} | " + " | ".join(cells) + " |")
    held = [str(i + 1) for i, _ in enumerate(CLAIMS) if all(over[t][i].holds for t in targets)]
    failed = [
        f"{i + 1} ({', '.join(t for t in targets if over[t][i].holds is False)})"
        for i, _ in enumerate(CLAIMS)
        if any(over[t][i].holds is False for t in targets)
    ]
    basis = "the means over seeds" if overall is not None else f"seed {seeds[0]}"
    lines += [
        "",
        f"On {basis}, in every target: holds: {', '.join(held) or 'none'}; "
        f"does not hold: {', '.join(failed) or 'none'}.",
        "",
        f"Comparisons ({basis}):",
        "",
    ]
    for t in targets:
        for i, title in enumerate(CLAIMS.values()):
            texts = "; ".join(c.text for c in over[t][i].comparisons) or "no data"
            lines.append(f"- {t}, {i + 1}. {title}: {texts}")
    lines.append("")
    return "\n".join(lines), data
