"""Choose a run's checkpoint on validation episodes, kept apart from the test seeds.

The periodic evaluations during training use few episodes (5-20), so several checkpoints of
a good run tie at 100% and the tie-break (mean reward) is noise: on LSA the checkpoint it chose
tested at 90% where a later one tested at 100%. Choosing among the top checkpoints on many more
episodes, seeded apart from the training evaluations and the test (:mod:`kvd.seeds`), takes
the choice off that noise without looking at the test.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from kvd.agents.run_folder import RunFolder
from kvd.atomic import write_json
from kvd.constants import ANY_TARGET, TARGETS
from kvd.evaluation import generalization, policy_eval
from kvd.seeds import VALIDATION_EPISODE_SEED

#: First reset seed of the validation episodes (:data:`kvd.seeds.VALIDATION_EPISODE_SEED`).
VALIDATION_FIRST_SEED = VALIDATION_EPISODE_SEED


@dataclass(frozen=True)
class CheckpointScore:
    """One candidate checkpoint and its scores.

    Attributes:
        steps: Env steps of the checkpoint.
        path: Model zip.
        eval_sr: Success rate of the periodic evaluation at that step (0..1).
        eval_reward: Mean episode reward of that evaluation.
        val_sr: Success rate over the validation episodes (0..1).
        val_reward: Mean episode reward over them.
        val_length: Mean episode length (steps) over them.
        val_sr_point: On unseen phantoms, the share whose tip came within delta of the target
            point (the paper's success); nan where not measured.
        val_sr_section: The same for the target's cross-section of the lumen
            (``EnvConfig.task.success_region``); nan where not measured.
    """

    steps: int
    path: Path
    eval_sr: float
    eval_reward: float
    val_sr: float
    val_reward: float
    val_length: float
    val_sr_point: float = math.nan
    val_sr_section: float = math.nan

    def to_dict(self) -> dict[str, Any]:
        d = {**asdict(self), "path": str(self.path)}
        for k in ("val_sr_point", "val_sr_section"):
            if not math.isfinite(d[k]):
                d[k] = None  # not measured (strict JSON has no NaN)
        return d


def _validate(zip_path: Path, out: Path, **eval_kw: Any) -> dict[str, Any]:
    """The validation summary of one checkpoint (``eval_kw``: :func:`evaluate_policy`'s
    keywords), reusing a finished one with the same seeds, tip and target that is newer than
    the checkpoint (a run trained again into the same folder rewrites its checkpoints)."""
    done = out / "metrics.json"
    if done.is_file() and done.stat().st_mtime >= zip_path.stat().st_mtime:
        summary: dict[str, Any] = json.loads(done.read_text("utf-8"))
        meta = summary.get("meta", {})
        first, n = eval_kw["first_seed"], eval_kw["episodes"]
        same = (meta.get("seeds"), meta.get("tip"), meta.get("target")) == (
            [first, first + n - 1],
            eval_kw["tip"],
            eval_kw["target"],
        )
        if same:
            return summary
    if out.exists():
        shutil.rmtree(out)  # no episode files of an earlier validation left beside the new ones
    return policy_eval.evaluate_policy(zip_path, out, **eval_kw)


def select_checkpoint(
    run_dir: str | Path,
    *,
    top: int = 5,
    episodes: int = 100,
    first_seed: int = VALIDATION_FIRST_SEED,
    target: str | None = None,
    tip: str = "oracle",
    platform_factory: Any = None,
    progress: bool = True,
    phantom_seeds: list[int] | None = None,
    pool_dir: str | Path | None = None,
) -> tuple[CheckpointScore, list[CheckpointScore]]:
    """Validate the ``top`` checkpoints of a run (by periodic evaluation) and choose one.

    With ``phantom_seeds`` (a policy for many anatomies) each candidate instead runs one
    deterministic episode per phantom ``Phantom.random(seed)`` and target (the run's target, or
    all three for a ``--target any`` run), through :func:`evaluate_on_phantoms`, which refuses
    the run's training phantoms; its validation success is the rate over all those episodes
    and its "reward" the negative mean movement over the BDA-star path (the tie-break). Keep
    these seeds apart from the ones the policy is tested on.

    Candidates are the checkpoints with a periodic evaluation, ranked by its success rate, then
    mean reward, then step (:meth:`kvd.agents.run_folder.RunFolder.evaluated_checkpoints`). Each runs
    ``episodes`` deterministic episodes with reset seeds ``first_seed ..`` (as ``kvd eval``),
    written to ``RUN/validation/sac_N_steps/``; a finished validation with the same seeds is
    reused, so an interrupted selection loses only the checkpoint it was on. The choice is
    the highest validation success rate, then mean reward, then the later step; it is written
    with every score to ``RUN/validation/selection.json`` (``RUN/validation/TARGET/`` for a
    target the run did not train on).

    Args:
        run_dir: ``kvd train`` run folder (``checkpoints/`` and ``eval/evaluations.npz``).
        top: Candidates validated.
        episodes: Validation episodes per candidate.
        first_seed: Reset seed of the first validation episode; keep it apart from the test
            seeds (``kvd eval`` starts at 0).
        target: None: the policy's training target (with ``phantom_seeds`` and a run trained
            on any target: all three).
        tip: ``"oracle"`` or ``"detector"``.
        platform_factory: Builds the platform (tests: a fake); None: the policy's sim.
        progress: tqdm bars over the episodes.
        phantom_seeds: Validate on these unseen anatomies instead of reset seeds of the
            training phantom(s).
        pool_dir: Load those phantoms from this pool (built there when missing).

    Returns:
        ``(chosen, candidates)``; candidates in the order validated.

    Raises:
        ValueError: Bad ``top``/``episodes``, a run without evaluated checkpoints, or a run
            trained on random targets validated without ``target``.
    """
    if not (isinstance(top, int) and top >= 1):
        raise ValueError(f"select_checkpoint: top must be an int >= 1, got {top!r}")
    if not (isinstance(episodes, int) and episodes >= 1):
        raise ValueError(f"select_checkpoint: episodes must be an int >= 1, got {episodes!r}")
    run = Path(run_dir)
    folder = RunFolder(run)
    rows = folder.evaluated_checkpoints()
    if not rows:
        raise ValueError(
            f"select_checkpoint: {run} has no checkpoint with a periodic evaluation "
            "(checkpoints/sac_N_steps.zip and eval/evaluations.npz; train with --eval-every "
            "a multiple of --checkpoint-every)"
        )
    trained = folder.read_config().target
    ranked = sorted(rows, key=lambda t: (t[2], t[3], t[0]), reverse=True)[:top]
    if phantom_seeds is not None:
        return _select_on_phantoms(
            run, ranked, trained, target, phantom_seeds, tip, pool_dir, progress
        )
    target = target or (trained if trained in TARGETS else None)
    if target not in TARGETS:
        raise ValueError(
            f"select_checkpoint: the run trained on {trained!r} targets: give target, one of "
            f"{TARGETS}"
        )
    # A run trained on one target keeps its validation in RUN/validation; other targets
    # (a run trained on random targets) get a folder each.
    out_dir = folder.validation_dir if target == trained else folder.validation_dir / target
    eval_kw = dict(
        target=target,
        episodes=episodes,
        tip=tip,
        first_seed=first_seed,
        platform_factory=platform_factory,
        progress=progress,
    )
    scores = []
    for steps, zip_path, sr, reward in ranked:
        summary = _validate(zip_path, out_dir / zip_path.stem, **eval_kw)
        m = summary["metrics"]
        validation = (
            m["sr_pct"]["mean"] / 100.0,
            m["episode_reward"]["mean"],
            m["episode_length"]["mean"],
        )
        scores.append(CheckpointScore(steps, zip_path, sr, reward, *validation))
    chosen = max(scores, key=lambda c: (c.val_sr, c.val_reward, c.steps))
    record = {
        "rule": "highest validation success rate, then mean reward, then the later step",
        "episodes": episodes,
        "seeds": [first_seed, first_seed + episodes - 1],
        "tip": tip,
        "target": target,
        "chosen": chosen.to_dict(),
        "candidates": [c.to_dict() for c in scores],
    }
    write_json(out_dir / "selection.json", record, indent=1)
    return chosen, scores


def _select_on_phantoms(
    run: Path,
    ranked: list[tuple[int, Path, float, float]],
    trained: str,
    target: str | None,
    seeds: list[int],
    tip: str,
    pool_dir: str | Path | None,
    progress: bool,
) -> tuple[CheckpointScore, list[CheckpointScore]]:
    """:func:`select_checkpoint` on unseen phantoms (``phantom_seeds``)."""
    if not seeds:
        raise ValueError("select_checkpoint: phantom_seeds is empty")
    if target is not None:
        targets: tuple[str, ...] = (target,)
    else:
        targets = TARGETS if trained not in TARGETS else (trained,)
    folder = run / "validation" / "phantoms"
    scores = []
    for steps, zip_path, sr, reward in ranked:
        out = folder / zip_path.stem
        done = out / "report.json"
        report = None
        if done.is_file() and done.stat().st_mtime >= zip_path.stat().st_mtime:
            saved = json.loads(done.read_text("utf-8"))
            same = (
                saved.get("meta", {}).get("seeds") == list(seeds)
                and saved["meta"].get("tip") == tip
                and sorted(saved["summary"]["targets"]) == sorted(targets)
            )
            report = saved if same else None
        if report is None:
            if out.exists():
                shutil.rmtree(out)
            rep = generalization.evaluate_on_phantoms(
                {t: zip_path for t in targets}, seeds, out, tip=tip, pool_dir=pool_dir,
                progress=progress,
            )  # fmt: skip
            report = {"meta": rep.meta, "summary": rep.summary()}
        per_target = report["summary"]["targets"]
        n = sum(v["n"] for v in per_target.values())
        k = sum(v["successes"] for v in per_target.values())
        ratios = [v["movement_ratio"] for v in per_target.values()]
        validation = (
            k / n if n else 0.0,
            -sum(ratios) / len(ratios),  # the tie-break: less movement over the path
            sum(v["steps"] * v["n"] for v in per_target.values()) / max(n, 1),
        )
        regions = [
            sum(float(v.get(f"sr_{g}", math.nan)) * v["n"] for v in per_target.values()) / max(n, 1)
            for g in ("point", "section")
        ]
        scores.append(CheckpointScore(steps, zip_path, sr, reward, *validation, *regions))
    chosen = max(scores, key=lambda c: (c.val_sr, c.val_reward, c.steps))
    record = {
        "rule": "highest success over the validation phantoms and targets, then the lower "
        "movement over the BDA-star path, then the later step",
        "episodes": len(seeds) * len(targets),
        "seeds": [min(seeds), max(seeds)],
        "phantom_seeds": list(seeds),
        "tip": tip,
        "target": targets[0] if len(targets) == 1 else ANY_TARGET,
        "chosen": chosen.to_dict(),
        "candidates": [c.to_dict() for c in scores],
    }
    write_json(folder / "selection.json", record, indent=1)
    # `kvd export-policy --validated` reads RUN/validation/selection.json.
    write_json(RunFolder(run).selection, record, indent=1)
    return chosen, scores


def format_pct(fraction: float) -> str:
    """A success rate in percent without rounding a real difference away: 0.995 -> "99.5"
    (not "100", which would look like a tie with a checkpoint at 100%), 1.0 -> "100"."""
    return f"{100 * fraction:.2f}".rstrip("0").rstrip(".")


def selection_table(chosen: CheckpointScore, scores: list[CheckpointScore]) -> str:
    """The candidates as a markdown table, the chosen one marked."""
    regions = any(math.isfinite(c.val_sr_section) for c in scores)
    lines = [
        "| checkpoint | eval SR % | validation SR % | validation reward | validation length |"
        + (" validation point / section % |" if regions else ""),
        "|---|---|---|---|---|" + ("---|" if regions else ""),
    ]
    for c in sorted(scores, key=lambda c: c.steps):
        mark = " (chosen)" if c is chosen else ""
        row = (
            f"| {c.steps}{mark} | {format_pct(c.eval_sr)} | {format_pct(c.val_sr)} | "
            f"{c.val_reward:.1f} | {c.val_length:.1f} |"
        )
        if regions:
            row += (
                " "
                + " / ".join(
                    format_pct(x) if math.isfinite(x) else "-"
                    for x in (c.val_sr_point, c.val_sr_section)
                )
                + " |"
            )
        lines.append(row)
    return "\n".join(lines) + "\n"
