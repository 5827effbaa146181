"""Console trials on disk and the paper's efficiency comparison (MSC vs KVD, time per target).

Every trial of ``kvd console`` is one ``trials/trial_NNNN.json`` in the session folder: a
:class:`kvd.evaluation.Trajectory` (reset info and step records, as ``kvd run`` writes them)
whose ``meta["trial"]`` says what the trial was (mode, target, policy, why it ended, wall
time). :func:`write_comparison` (``kvd table --trials DIR``) reads them back and writes the
paper's efficiency figure and a markdown table: procedure time per target for master-slave
control (the operator's manual trials) against KVD (the policy's), mean and spread over the
trials that reached the target.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kvd import atomic
from kvd.evaluation.metrics import episode_metrics, mean_std
from kvd.evaluation.rollout import Trajectory, to_jsonable
from kvd.evaluation.tables import format_mean_std

#: Trial modes and the method names of the paper's comparison.
METHODS = {"manual": "MSC", "autonomous": "KVD", "takeover": "KVD, taken over"}
#: The paper's efficiency figures (s), ALLVAS robot: master-slave control vs KVD.
PAPER_TIME_S = {
    ("MSC", "LCA"): 66.9,
    ("MSC", "BCA"): 142.8,
    ("KVD", "LCA"): 44.9,
    ("KVD", "BCA"): 70.4,
}
_TARGET_ORDER = ("LSA", "LCA", "BCA")


@dataclass(frozen=True)
class TrialResult:
    """The figures of one saved trial.

    Attributes:
        path: The trial file.
        trial: Trial number in its session.
        session: Session folder name.
        mode: ``manual``, ``autonomous`` or ``takeover`` (an autonomous trial the operator
            took over).
        target: LSA, LCA or BCA.
        policy: Policy name (autonomous trials), else None.
        success: Whether the tip reached the target.
        end_reason: Why the trial ended.
        steps: Env steps.
        wall_time_s: Wall time from the start request to the end (reset and knowledge included).
        motor_time_s: Motor time T_P + T_R of the executed moves.
        movement_mm: Executed translation travel.
        retraction_mm: Executed backward translation.
        time_scale: Sim pacing of the session (wall time per motor time; 0: not paced;
            None on the bench, which takes its own time).
    """

    path: Path
    trial: int
    session: str
    mode: str
    target: str
    policy: str | None
    success: bool
    end_reason: str
    steps: int
    wall_time_s: float
    motor_time_s: float
    movement_mm: float
    retraction_mm: float
    time_scale: float | None

    @property
    def method(self) -> str:
        return METHODS.get(self.mode, self.mode)

    @property
    def procedure_time_s(self) -> float:
        """The trial's time as the robot would take it: the wall time, plus the part of the
        motor time an unpaced sim did not wait (``time_scale`` below 1)."""
        if self.time_scale is None:
            return self.wall_time_s
        return self.wall_time_s + max(0.0, 1.0 - self.time_scale) * self.motor_time_s


def trial_path(session_dir: Path, trial: int) -> Path:
    """Where trial number ``trial`` of a session is saved."""
    return Path(session_dir) / "trials" / f"trial_{trial:04d}.json"


def load_trial(path: str | Path) -> TrialResult:
    """Read one trial file.

    Raises:
        ValueError: Not a console trial file (no ``meta.trial``).
    """
    p = Path(path)
    traj = Trajectory.load(p)
    t = traj.meta.get("trial")
    if not isinstance(t, dict):
        raise ValueError(f"{p} is not a kvd console trial (no meta.trial)")
    m = episode_metrics(traj)
    return TrialResult(
        path=p,
        trial=int(t["trial"]),
        session=p.parent.parent.name,
        mode=str(t["mode"]),
        target=str(t["target"]),
        policy=t.get("policy"),
        success=bool(m.success),
        end_reason=str(t.get("end_reason", "")),
        steps=int(m.episode_length),
        wall_time_s=float(t["wall_time_s"]),
        motor_time_s=float(m.motor_time_s),
        movement_mm=float(m.movement_distance_mm),
        retraction_mm=float(m.retracement_distance_mm),
        time_scale=t.get("time_scale"),
    )


def find_trials(dirs: Iterable[str | Path]) -> list[TrialResult]:
    """Every trial under the given folders (a session folder, or a folder of sessions).

    Raises:
        FileNotFoundError: A folder does not exist, or none holds a trial.
    """
    found: list[TrialResult] = []
    for d in dirs:
        d = Path(d)
        if not d.is_dir():
            raise FileNotFoundError(f"no such folder: {d}")
        for p in sorted(d.rglob("trials/trial_*.json")):
            found.append(load_trial(p))
    if not found:
        raise FileNotFoundError(
            "no console trials (trials/trial_NNNN.json) under "
            + ", ".join(str(d) for d in dirs)
            + ": run trials with `kvd console` first"
        )
    return found


def _groups(trials: Sequence[TrialResult]) -> dict[tuple[str, str], list[TrialResult]]:
    groups: dict[tuple[str, str], list[TrialResult]] = {}
    order = {t: i for i, t in enumerate(_TARGET_ORDER)}
    methods = list(METHODS.values())
    for t in sorted(
        trials,
        key=lambda t: (
            order.get(t.target, 9),
            methods.index(t.method) if t.method in methods else 9,
        ),
    ):
        groups.setdefault((t.target, t.method), []).append(t)
    return groups


def comparison(trials: Sequence[TrialResult]) -> list[dict[str, Any]]:
    """One row per (target, method): counts and mean/std of the figures. Times, movement
    and retraction are over the trials that reached the target (a failed trial has no time
    to target); ``n_reached / n_trials`` gives the success rate."""
    rows = []
    for (target, method), group in _groups(trials).items():
        ok = [t for t in group if t.success]
        row: dict[str, Any] = {
            "target": target,
            "method": method,
            "n_trials": len(group),
            "n_reached": len(ok),
            "paper_time_s": PAPER_TIME_S.get((method, target)),
        }
        keys = ("procedure_time_s", "wall_time_s", "motor_time_s", "movement_mm", "retraction_mm")
        for key in (*keys, "steps"):
            m, s = mean_std(float(getattr(t, key)) for t in ok)
            row[key] = {"mean": m, "std": s}
        rows.append(row)
    return rows


def _time_note(trials: Sequence[TrialResult]) -> str:
    scales = {t.time_scale for t in trials}
    if scales == {None}:
        return "Wall times on the bench."
    if len(scales) > 1:
        return (
            "WARNING: the trials mix sim pacing settings (--time-scale "
            + ", ".join("bench" if s is None else f"{s:g}" for s in sorted(scales, key=str))
            + "): their wall times do not compare."
        )
    (scale,) = scales
    if scale == 0:
        return "Sim trials without pacing (--time-scale 0): the wall time is computing only."
    return f"Sim trials paced at {scale:g} x the robot's motor time (--time-scale {scale:g})."


def comparison_table(trials: Sequence[TrialResult]) -> str:
    """The efficiency comparison as markdown (rows from :func:`comparison`)."""
    head = [
        "Target",
        "Method",
        "Reached",
        "Procedure time (s)",
        "Wall time (s)",
        "Motor time (s)",
        "Movement (mm)",
        "Retraction (mm)",
        "Steps",
        "Paper (s)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(head)) + "|"]
    for r in comparison(trials):

        def cell(key: str, digits: int = 1, row: dict[str, Any] = r) -> str:
            return format_mean_std(row[key]["mean"], row[key]["std"], digits)

        paper = r["paper_time_s"]
        lines.append(
            "| "
            + " | ".join(
                [
                    r["target"],
                    r["method"],
                    f"{r['n_reached']}/{r['n_trials']}",
                    cell("procedure_time_s"),
                    cell("wall_time_s"),
                    cell("motor_time_s"),
                    cell("movement_mm"),
                    cell("retraction_mm"),
                    cell("steps", 0),
                    "-" if paper is None else f"{paper:.1f}",
                ]
            )
            + " |"
        )
    lines.append("")
    lines.append(
        "Mean ± std (ddof 0) over the trials that reached the target. Wall time: from the "
        "start of the trial (reset, segmentation and planning included) to its end. "
        "Procedure time: the wall time on the bench or on a sim paced at the robot's motor "
        "time; on an unpaced sim (--time-scale 0) the wall time plus the motor time the robot "
        "would have taken. MSC: the operator's manual trials through the console; KVD: the "
        "policy in test mode (Algorithm 1). Paper: ALLVAS robot, trained operators (MSC) and "
        "KVD. " + _time_note(trials)
    )
    return "\n".join(lines) + "\n"


def efficiency_figure(trials: Sequence[TrialResult], path: str | Path) -> Path:
    """The paper's efficiency figure: procedure time per target, one bar per method (mean,
    std as error bar, every trial as a dot), the paper's figures as open diamonds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = comparison(trials)
    targets = [t for t in _TARGET_ORDER if any(r["target"] == t for r in rows)]
    targets += sorted({r["target"] for r in rows} - set(targets))
    methods = [m for m in METHODS.values() if any(r["method"] == m for r in rows)]
    width = 0.8 / max(len(methods), 1)
    colors = {"MSC": "#4c72b0", "KVD": "#dd8452", "KVD, taken over": "#8c8c8c"}
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(targets), 3.6))
    groups = _groups(trials)
    paper_labelled = False
    for j, method in enumerate(methods):
        for i, target in enumerate(targets):
            x = i + (j - (len(methods) - 1) / 2) * width
            ok = [t.procedure_time_s for t in groups.get((target, method), []) if t.success]
            if ok:
                m, s = mean_std(ok)
                ax.bar(
                    x,
                    m,
                    width * 0.9,
                    yerr=s,
                    capsize=3,
                    color=colors.get(method, "#55a868"),
                    label=method if i == 0 else None,
                )
                ax.plot([x] * len(ok), ok, "k.", ms=3)
            group = groups.get((target, method), [])
            if group:
                top = max(ok) if ok else 0.0
                ax.annotate(
                    f"{len(ok)}/{len(group)}",
                    (x, top),
                    xytext=(0, 4),
                    textcoords="offset points",
                    ha="center",
                    fontsize=7,
                )
            paper = PAPER_TIME_S.get((method, target))
            if paper is not None:
                label = None if paper_labelled else "paper (ALLVAS)"
                ax.plot(x, paper, "D", mfc="none", mec="k", ms=6, label=label)
                paper_labelled = True
    ax.set_xticks(range(len(targets)), targets)
    ax.set_ylabel("procedure time (s)")
    ax.set_title("Efficiency: master-slave control vs KVD")
    ax.set_ylim(0, ax.get_ylim()[1] * 1.25)  # room for the legend above the bars
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, frameon=False, loc="upper left", numpoints=1, ncols=3)
    ax.spines[["top", "right"]].set_visible(False)
    fig.tight_layout()
    out = Path(path)
    with atomic.atomic_write(out, "wb") as handle:
        fig.savefig(handle, dpi=150, format="png")
    plt.close(fig)
    return out


def write_comparison(dirs: Sequence[str | Path], out: str | Path | None = None) -> list[Path]:
    """``kvd table --trials DIR``: ``efficiency.md``, ``efficiency.png`` and
    ``efficiency.json`` in ``out`` (default: the first folder).

    Raises:
        FileNotFoundError: No trials found (see :func:`find_trials`).
    """
    trials = find_trials(dirs)
    out_dir = Path(out) if out is not None else Path(dirs[0])
    out_dir.mkdir(parents=True, exist_ok=True)
    md = atomic.write_text(
        out_dir / "efficiency.md",
        f"# Efficiency: MSC vs KVD ({len(trials)} console trials)\n\n" + comparison_table(trials),
    )
    rows = comparison(trials)
    data = to_jsonable({"rows": rows, "trials": [_trial_json(t) for t in trials]})
    js = atomic.write_json(out_dir / "efficiency.json", data, indent=1)
    png = efficiency_figure(trials, out_dir / "efficiency.png")
    return [md, png, js]


def _trial_json(t: TrialResult) -> dict[str, Any]:
    d = {k: getattr(t, k) for k in t.__dataclass_fields__}
    d["path"] = str(t.path)
    return d
