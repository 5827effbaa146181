"""Markdown tables of evaluation metrics in the layout of the paper's Table I."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from kvd.config import VARIANTS


@dataclass(frozen=True)
class Column:
    """One metric column.

    Attributes:
        key: Metric name in a summary (``kvd.evaluation.metrics.METRIC_NAMES``).
        title: Column title (the paper's where the paper has the column).
        higher_is_better: Direction of "best" (the arrow in the title).
        digits: Decimals.
        with_std: Show ``mean ± std``; else the mean only (SR %).
    """

    key: str
    title: str
    higher_is_better: bool
    digits: int = 1
    with_std: bool = True


# The paper's Table I columns, then the extra figures kvd adds (boundary distance in mm and
# normalized by the NDT, procedure time) so they sit beside them.
PAPER_COLUMNS: tuple[Column, ...] = (
    Column("sr_pct", "SR %", True, 0, with_std=False),
    Column("episode_reward", "Episode reward", True),
    Column("episode_length", "Episode length", False),
    Column("movement_distance_mm", "Movement distances (mm)", False),
    Column("boundary_distance_px", "Boundary distances (px)", True),
    Column("retracement_distance_mm", "Retracement distances (mm)", False),
)
EXTRA_COLUMNS: tuple[Column, ...] = (
    Column("boundary_distance_mm", "Boundary distances (mm)", True, 2),
    Column("boundary_distance_ndt", "Boundary distances (NDT)", True, 2),
    Column("procedure_time_s", "Procedure time (s)", False),
)
TABLE_COLUMNS: tuple[Column, ...] = PAPER_COLUMNS + EXTRA_COLUMNS

# Which of PC / EO / PNR each variant has on (kvd+state and state are not in the paper).
VARIANT_FLAGS: dict[str, tuple[bool, bool, bool]] = {
    name: (v.pretrained_cnn, v.explicit_observation, v.path_reward) for name, v in VARIANTS.items()
}


def format_mean_std(mean: float, std: float | None, digits: int = 1) -> str:
    """``"12.3 ± 4.5"`` (``std`` None: the mean alone; NaN: ``"-"``)."""
    if mean is None or not math.isfinite(mean):
        return "-"
    if std is None:
        return f"{mean:.{digits}f}"
    s = std if math.isfinite(std) else float("nan")
    return f"{mean:.{digits}f} ± {s:.{digits}f}"


def _reward_group(variant: str) -> str:
    # The paper bolds rewards within each reward model: PNR values are lower by construction
    # and "incomparable" with the Euclidean ones.
    flags = VARIANT_FLAGS.get(variant)
    return "pnr" if flags and flags[2] else "euclidean"


def _best_rows(rows: Mapping[str, Mapping[str, Any]], col: Column, digits: int) -> set[str]:
    """Variants holding the best (rounded, so printed ties all get bold) value of ``col``."""
    groups: dict[str, list[tuple[str, float]]] = {}
    for variant, summary in rows.items():
        m = summary["metrics"].get(col.key, {}).get("mean")
        if m is None or not math.isfinite(m):
            continue
        g = _reward_group(variant) if col.key == "episode_reward" else ""
        groups.setdefault(g, []).append((variant, round(m, digits)))
    best: set[str] = set()
    for members in groups.values():
        pick = max if col.higher_is_better else min
        top = pick(v for _, v in members)
        best |= {name for name, v in members if v == top}
    return best


def ablation_table(
    results: Mapping[str, Mapping[str, Mapping[str, Any]]],
    columns: Sequence[Column] = TABLE_COLUMNS,
) -> str:
    """The Table I layout as markdown: rows = variants per target, columns = the metrics.

    The best value of each column within a target is bold (ties all bold); episode rewards
    are compared only between variants with the same reward model (marked † for the
    Euclidean reward, as in the paper).

    Args:
        results: ``{target: {variant: summary}}`` with summaries from
            :func:`kvd.evaluation.metrics.summarize` (rows keep the given order).
        columns: Metric columns.
    """
    head = ["Task", "Method", "PC", "EO", "PNR"]
    head += [f"{c.title} {'↑' if c.higher_is_better else '↓'}" for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for target, rows in results.items():
        best = {c.key: _best_rows(rows, c, c.digits) for c in columns}
        for variant, summary in rows.items():
            flags = VARIANT_FLAGS.get(variant, (False, False, False))
            cells = [target, variant] + ["✓" if f else "" for f in flags]
            for c in columns:
                stat = summary["metrics"].get(c.key, {})
                text = format_mean_std(
                    stat.get("mean", float("nan")),
                    stat.get("std") if c.with_std else None,
                    c.digits,
                )
                if variant in best[c.key]:
                    text = f"**{text}**"
                if c.key == "episode_reward" and _reward_group(variant) == "euclidean":
                    text += " †"
                cells.append(text)
            n = summary.get("n_episodes")
            if n is not None:
                cells[1] = f"{variant} (n={n})"
            lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "Mean ± std (ddof 0) over the test episodes; best per task in bold. † Euclidean "
        "reward (CathSim-style), not comparable with the PNR rewards. Boundary distances in "
        "px are full-resolution (2448 px wide) camera pixels; NDT: normalized by the local "
        "vessel size (1 at the centre line)."
    )
    return "\n".join(lines) + "\n"


def metrics_table(summary: Mapping[str, Any], columns: Sequence[Column] = TABLE_COLUMNS) -> str:
    """A two-column markdown table (metric, mean ± std) of one evaluation."""
    lines = ["| Metric | Value |", "|---|---|"]
    for c in columns:
        stat = summary["metrics"].get(c.key, {})
        text = format_mean_std(
            stat.get("mean", float("nan")), stat.get("std") if c.with_std else None, c.digits
        )
        lines.append(f"| {c.title} {'↑' if c.higher_is_better else '↓'} | {text} |")
    lines.append(f"| Episodes | {summary.get('n_episodes', '-')} |")
    return "\n".join(lines) + "\n"


def format_seed_stat(stat: Any, digits: int = 1) -> str:
    """``"85.0 ± 10.0 [60.2, 100.0]"`` (mean ± std over seeds [95% interval]); one seed: the
    value alone; none: ``"-"``."""
    mean = getattr(stat, "mean", float("nan"))
    if stat is None or not math.isfinite(mean):
        return "-"
    if stat.n < 2:
        return f"{mean:.{digits}f}"
    lo, hi = stat.ci95
    return f"{mean:.{digits}f} ± {stat.std:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def seed_table(
    agg: Mapping[str, Mapping[str, Mapping[str, Any]]],
    columns: Sequence[Column] = TABLE_COLUMNS,
) -> str:
    """Table I over training seeds: per cell the mean over seeds of the test means, their
    std and the 95% interval (:func:`kvd.evaluation.seeds.aggregate_seeds`); the best mean per
    target is bold, as in :func:`ablation_table`.

    Args:
        agg: ``{target: {variant: {"seeds": [...], "metrics": {key: SeedStat}}}}``.
        columns: Metric columns.
    """
    head = ["Task", "Method", "PC", "EO", "PNR"]
    head += [f"{c.title} {'↑' if c.higher_is_better else '↓'}" for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for target, rows in agg.items():
        as_means = {
            v: {"metrics": {k: {"mean": st.mean} for k, st in cell["metrics"].items()}}
            for v, cell in rows.items()
        }
        best = {c.key: _best_rows(as_means, c, max(c.digits, 1)) for c in columns}
        for variant, cell in rows.items():
            flags = VARIANT_FLAGS.get(variant, (False, False, False))
            n = len(cell["seeds"])
            cells = [target, f"{variant} ({n} seed{'s' * (n != 1)})"]
            cells += ["✓" if f else "" for f in flags]
            for c in columns:
                # SR over seeds is a mean of percentages: one decimal (96.7, not 97).
                digits = max(c.digits, 1)
                text = format_seed_stat(cell["metrics"].get(c.key), digits)
                if variant in best[c.key]:
                    text = f"**{text}**"
                if c.key == "episode_reward" and _reward_group(variant) == "euclidean":
                    text += " †"
                cells.append(text)
            lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        "Mean ± std [95% interval] over training seeds of each run's test mean (std ddof 1; "
        "Student-t interval with n - 1 degrees of freedom, SR clipped to 0-100); best mean per "
        "task in bold. † Euclidean reward, not comparable with the PNR rewards. Boundary "
        "distances in px are full-resolution (2448 px wide) camera pixels."
    )
    return "\n".join(lines) + "\n"
