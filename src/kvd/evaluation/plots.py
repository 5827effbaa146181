"""Figures of the paper's experiments: training curves from monitor CSVs, trajectory panels."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kvd.evaluation.rollout import Trajectory


@dataclass(frozen=True)
class TrainingCurve:
    """Episodes of one training run, in the order they ended.

    Attributes:
        timesteps: (n,) env steps done when each episode ended.
        rewards: (n,) episode rewards.
        lengths: (n,) episode lengths (steps).
        successes: (n,) bool, whether each episode reached the target.
    """

    timesteps: np.ndarray
    rewards: np.ndarray
    lengths: np.ndarray
    successes: np.ndarray


def load_monitor(run_dir: str | Path) -> TrainingCurve:
    """Read the SB3 monitor CSVs of a ``kvd train`` run (``monitor/*.monitor.csv``).

    With several envs, episodes are merged by wall time (column ``t``).

    Raises:
        FileNotFoundError: No monitor CSV in the run folder.
    """
    files = sorted((Path(run_dir) / "monitor").glob("*.monitor.csv"))
    if not files:
        raise FileNotFoundError(f"no monitor/*.monitor.csv in {run_dir}")
    rows: list[tuple[float, float, int, bool]] = []
    for f in files:
        with open(f, encoding="utf-8") as fh:
            for r in csv.DictReader(line for line in fh if not line.startswith("#")):
                rows.append(
                    (float(r["t"]), float(r["r"]), int(r["l"]), r.get("is_success") == "True")
                )
    rows.sort(key=lambda r: r[0])
    lengths = np.array([r[2] for r in rows], dtype=np.int64)
    return TrainingCurve(
        timesteps=np.cumsum(lengths),
        rewards=np.array([r[1] for r in rows], dtype=np.float64),
        lengths=lengths,
        successes=np.array([r[3] for r in rows], dtype=bool),
    )


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average over up to ``window`` values (shorter at the start)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0 or window <= 1:
        return v.copy()
    c = np.concatenate([[0.0], np.cumsum(v)])
    idx = np.arange(1, v.size + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_training_curves(
    curves: Mapping[str, TrainingCurve],
    path: str | Path,
    *,
    title: str = "",
    window: int = 50,
) -> Path:
    """Mean episode reward and episode length against training steps, one line per variant
    (the paper's BCA training figures), smoothed over ``window`` episodes; writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for name, c in curves.items():
        axes[0].plot(c.timesteps, smooth(c.rewards, window), label=name, lw=1.2)
        axes[1].plot(c.timesteps, smooth(c.lengths, window), label=name, lw=1.2)
    axes[0].set_ylabel("mean episode reward")
    axes[1].set_ylabel("episode length (steps)")
    for ax in axes:
        ax.set_xlabel("training steps")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{title} (moving average over {window} episodes)".strip())
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def load_evaluations(run_dir: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """``(steps, success rate)`` of a run's training-time evaluations (``eval/evaluations.npz``).

    Raises:
        FileNotFoundError: The run has no evaluations (trained with ``--eval-every 0``).
    """
    f = Path(run_dir) / "eval" / "evaluations.npz"
    if not f.is_file():
        raise FileNotFoundError(f"{run_dir} has no evaluations ({f}); train with --eval-every N")
    with np.load(f) as d:
        steps = np.asarray(d["timesteps"])
        succ = np.asarray(d["successes"], dtype=float).mean(axis=1) if "successes" in d else None
    if succ is None:
        raise FileNotFoundError(f"{f} holds no success flags")
    return steps, succ


def plot_evaluations(runs: Mapping[str, str | Path], path: str | Path, *, title: str = "") -> Path:
    """Evaluation success rate against training steps, one line per labelled run; a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4), constrained_layout=True)
    for label, run in runs.items():
        steps, sr = load_evaluations(run)
        ax.plot(steps, 100 * sr, marker="o", ms=3, lw=1.2, label=label)
    ax.set_xlabel("training steps")
    ax.set_ylabel("evaluation SR %")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tip_points_px(trajectory: Trajectory) -> np.ndarray:
    """(n + 1, 2) tip positions (frame px) of an episode: the start, then after each step."""
    pts = [trajectory.reset_info.get("tip_px")] + [s.get("tip_px") for s in trajectory.steps]
    return np.array([p for p in pts if p is not None], dtype=np.float64).reshape(-1, 2)


def plot_trajectories(
    panels: Mapping[str, Sequence[Trajectory]],
    background: np.ndarray | None,
    path: str | Path,
    *,
    title: str = "",
    paths_px: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Tip points of all test episodes of each variant over the camera image, one panel per
    variant (the paper's trajectory figure); success in green, failure in red, the target
    as a cross, and a panel's entry of ``paths_px`` ((n, 2) frame px, e.g. the BDA-star
    path) as a blue line. Writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(len(panels), 1)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.8 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (name, trajs) in zip(axes.ravel(), panels.items(), strict=False):
        if background is not None:
            ax.imshow(background, cmap="gray", vmin=0, vmax=255)
        planned = None if paths_px is None else paths_px.get(name)
        if planned is not None and len(planned):
            pp = np.asarray(planned, dtype=np.float64)
            ax.plot(pp[:, 0], pp[:, 1], "-", color="tab:blue", lw=1.0, alpha=0.8)
        n_ok = 0
        for t in trajs:
            p = tip_points_px(t)
            ok = t.success
            n_ok += ok
            color = "tab:green" if ok else "tab:red"
            ax.plot(p[:, 0], p[:, 1], "-", color=color, lw=0.5, alpha=0.4)
            ax.scatter(p[:, 0], p[:, 1], s=5, color=color, alpha=0.7)
        targets = [t.reset_info["target_px"] for t in trajs if t.reset_info.get("target_px")]
        if targets:
            tx, ty = targets[0]
            ax.plot([tx], [ty], "x", color="yellow", ms=9, mew=2)
        ax.set_title(f"{name}: {n_ok}/{len(trajs)} reached", fontsize=9)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
