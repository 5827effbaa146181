"""The results of a reproduce folder, whichever backend made them: Table I (over seeds when
there are several), the paper's ordering claims, figures, and where each run ran."""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kvd.agents.run_folder import RunFolder
from kvd.atomic import write_json, write_text
from kvd.config.variants import VARIANT_NAMES
from kvd.evaluation.claims import claims_section, means_of
from kvd.evaluation.reproduce.plan import TARGETS, TEST_DIR, describe_training, saved_config
from kvd.evaluation.reproduce.task import ATTEMPTS_FILE
from kvd.evaluation.rollout import to_jsonable
from kvd.evaluation.seeds import aggregate_seeds, means
from kvd.evaluation.tables import ablation_table, seed_table


def _log(msg: str) -> None:
    print(msg, file=sys.stdout, flush=True)


@dataclass(frozen=True)
class RunResult:
    """One tested run of a reproduce folder."""

    target: str
    variant: str
    seed: int
    run_dir: Path
    summary: dict[str, Any]


def _order(names: Iterable[str], pref: tuple[str, ...]) -> list[str]:
    return sorted(names, key=lambda n: (pref.index(n) if n in pref else len(pref), n))


def _seed_of(run_dir: Path, cell: Path) -> int | None:
    if run_dir != cell:
        try:
            return int(run_dir.name.removeprefix("seed_"))
        except ValueError:
            return None
    try:  # a run folder from before seeds: its config says
        return RunFolder(run_dir).read_config().run.seed
    except (OSError, ValueError):  # no config, or one that does not read (ConfigError)
        return 0


def collect_runs(out_dir: str | Path, seeds: Iterable[int] | None = None) -> list[RunResult]:
    """Every tested run under a reproduce folder (``TARGET/VARIANT/seed_S/test/`` and the
    older ``TARGET/VARIANT/test/``), in the paper's order (targets LSA, LCA, BCA; variants
    baseline .. kvd, then any others; then seed), optionally only ``seeds``."""
    out = Path(out_dir)
    keep = None if seeds is None else set(seeds)
    found: dict[tuple[str, str, int], RunResult] = {}
    files = list(out.glob(f"*/*/{TEST_DIR}/metrics.json"))
    files += list(out.glob(f"*/*/seed_*/{TEST_DIR}/metrics.json"))
    for f in files:
        run_dir = f.parent.parent
        cell = run_dir if run_dir.parent.parent == out else run_dir.parent
        target, variant = cell.parent.name, cell.name
        seed = _seed_of(run_dir, cell)
        if seed is None or (keep is not None and seed not in keep):
            continue
        summary = json.loads(f.read_text(encoding="utf-8"))
        found.setdefault(
            (target, variant, seed), RunResult(target, variant, seed, run_dir, summary)
        )
    targets = _order({k[0] for k in found}, TARGETS)
    variants = _order({k[1] for k in found}, VARIANT_NAMES)
    return [
        found[k]
        for t in targets
        for v in variants
        for k in sorted(k for k in found if k[:2] == (t, v))
    ]


def by_seed(runs: Iterable[RunResult]) -> dict[int, dict[str, dict[str, dict[str, Any]]]]:
    """``{seed: {target: {variant: summary}}}`` (the order of ``runs`` kept)."""
    out: dict[int, dict[str, dict[str, dict[str, Any]]]] = {}
    for r in runs:
        out.setdefault(r.seed, {}).setdefault(r.target, {})[r.variant] = r.summary
    return dict(sorted(out.items()))


def collect_results(
    out_dir: str | Path, seed: int | None = None
) -> dict[str, dict[str, dict[str, Any]]]:
    """``{target: {variant: summary}}`` of one seed's tests (None: the lowest seed there)."""
    per = by_seed(collect_runs(out_dir))
    if not per:
        return {}
    return per[min(per) if seed is None else seed] if seed is None or seed in per else {}


def attempts(run_dir: Path) -> list[dict[str, Any]]:
    """The starts recorded in a run's ``attempts.jsonl`` (host, node, device, step)."""
    try:
        lines = (run_dir / ATTEMPTS_FILE).read_text(encoding="utf-8").splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


def where_ran(run_dir: Path) -> str:
    """``host (node 1a2b3c4d), cuda:0, 2 starts`` of a run's last start, or ``""``."""
    starts = attempts(run_dir)
    if not starts:
        return ""
    last = starts[-1]
    node = f" (node {last['node'][:8]})" if last.get("node") else ""
    n = len(starts)
    resumed = [s["steps"] for s in starts[1:] if s.get("state") == "resume"]
    more = f", resumed from step {resumed[-1]}" if resumed else ""
    return (
        f"{last.get('host', '?')}{node}, {last.get('device', '?')}, {n} start{'s' * (n > 1)}{more}"
    )


def remake_table(
    out_dir: str | Path, *, quiet: bool = True, seeds: Iterable[int] | None = None
) -> list[Path]:
    """Write ``table.md`` and ``results.json`` from the saved tests of a reproduce folder.

    One seed: Table I over the test episodes. Several: Table I over seeds (mean ± std and 95%
    interval of the runs' test means), then each seed's own table. Both: the paper's ordering
    claims checked (per seed and on the means), how each run was sized and where it ran.

    Raises:
        FileNotFoundError: No saved test under ``out_dir`` (of ``seeds``).
    """
    out = Path(out_dir)
    runs = collect_runs(out, seeds)
    per_seed = by_seed(runs)
    if not per_seed:
        raise FileNotFoundError(
            f"no {TEST_DIR}/metrics.json under {out}/TARGET/VARIANT/seed_S/"
            + ("" if seeds is None else f" for seeds {sorted(set(seeds))}")
        )
    lines = ["# Table I (reproduced in simulation)", ""]
    data: dict[str, Any] = {"seeds": list(per_seed), "per_seed": per_seed}
    if len(per_seed) == 1:
        ((seed, results),) = per_seed.items()
        lines += [f"Training seed {seed}.", "", ablation_table(results)]
        section, claims = claims_section({seed: means_of(results)})
    else:
        agg = aggregate_seeds(per_seed)
        lines += [
            f"Over training seeds {', '.join(map(str, per_seed))}: each seed's run is trained "
            "and tested on its own.",
            "",
            seed_table(agg),
        ]
        data["over_seeds"] = {
            t: {
                v: {
                    **{k: c[k] for k in ("seeds", "n_episodes")},
                    "metrics": {m: st.as_dict() for m, st in c["metrics"].items()},
                }
                for v, c in rows.items()
            }
            for t, rows in agg.items()
        }
        section, claims = claims_section(
            {s: means_of(r) for s, r in per_seed.items()}, means_of(means(agg))
        )
    lines.append(section)
    data["claims"] = claims
    if len(per_seed) > 1:
        lines += ["## Per seed", ""]
        for seed, results in per_seed.items():
            lines += [f"### Seed {seed}", "", ablation_table(results)]
    lines += ["## Runs", ""]
    described: set[tuple[str, str]] = set()
    for r in runs:
        cfg = saved_config(r.run_dir)
        if cfg is not None and (r.target, r.variant) not in described:
            described.add((r.target, r.variant))
            lines.append(f"- {describe_training(cfg)}")
    where = [(r, where_ran(r.run_dir)) for r in runs]
    if any(w for _, w in where):
        lines += ["", "Where each run ran (its last start):", ""]
        lines += [f"- {r.target} {r.variant} seed {r.seed}: {w}" for r, w in where if w]
    any_meta = runs[0].summary.get("meta", {})
    lines += [
        "",
        f"Test tip source: {any_meta.get('tip', '?')}; reset seeds "
        f"{any_meta.get('seeds', '?')}; deterministic policy.",
        "",
    ]
    table = out / "table.md"
    write_text(table, "\n".join(lines))
    write_json(out / "results.json", to_jsonable(data), indent=1)
    if not quiet:
        print("\n".join(lines))
    _log(f"wrote {table} and {out / 'results.json'}")
    return [table, out / "results.json"]


def remake_figures(
    out_dir: str | Path,
    *,
    curves: bool = True,
    window: int = 50,
    seeds: Iterable[int] | None = None,
) -> list[Path]:
    """Write ``TARGET_trajectories.png`` (and ``TARGET_training_curves.png``) per target from
    the saved tests and monitor CSVs of a reproduce folder; with several seeds, one pair per
    seed (``TARGET_trajectories_seedS.png`` ...)."""
    import cv2

    from kvd.evaluation.plots import load_monitor, plot_training_curves, plot_trajectories
    from kvd.evaluation.policy_eval import load_trajectories

    out = Path(out_dir)
    runs = collect_runs(out, seeds)
    seed_list = sorted({r.seed for r in runs})
    written: list[Path] = []
    for seed in seed_list:
        suffix = "" if len(seed_list) == 1 else f"_seed{seed}"
        title_seed = "" if len(seed_list) == 1 else f", seed {seed}"
        for target in _order({r.target for r in runs if r.seed == seed}, TARGETS):
            rows = [r for r in runs if r.seed == seed and r.target == target]
            panels = {r.variant: load_trajectories(r.run_dir / TEST_DIR) for r in rows}
            bg = None
            for r in rows:
                f = r.run_dir / TEST_DIR / "background.png"
                if f.is_file():
                    bg = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                    break
            path = out / f"{target}_trajectories{suffix}.png"
            written.append(plot_trajectories(panels, bg, path, title=f"{target}{title_seed}"))
            if curves:
                monitors = {}
                for r in rows:
                    try:
                        monitors[r.variant] = load_monitor(r.run_dir)
                    except FileNotFoundError:
                        continue
                if monitors:
                    path = out / f"{target}_training_curves{suffix}.png"
                    title = f"{target} training{title_seed}"
                    written.append(plot_training_curves(monitors, path, title=title, window=window))
    for p in written:
        _log(f"wrote {p}")
    return written
