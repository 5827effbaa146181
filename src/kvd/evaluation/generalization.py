"""Evaluation on anatomies a policy never saw: SR per target (Wilson 95%), per arch type,
movement over the BDA-star path length, retraction, and a picture of every failed episode.

One deterministic test episode per (phantom, target), phantoms ``Phantom.random(seed)``.
The protocol cannot leak: the phantom seeds a policy trained on are in its config
(``TrainConfig.env.phantoms.seeds``, also inside an exported ``.pt``), and
:func:`check_unseen` refuses any overlap. ``kvd eval --phantoms`` and
``python -m benchmarks.generalization`` both run :func:`evaluate_on_phantoms`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kvd import atomic
from kvd.agents.run_folder import RunFolder, training_seed_ranges
from kvd.config import TrainConfig, from_dict
from kvd.constants import ANY_TARGET, ARCH_TYPES, SUCCESS_REGIONS, TARGETS
from kvd.envs import sim_camera
from kvd.evaluation.metrics import episode_metrics
from kvd.evaluation.plots import plot_trajectories
from kvd.evaluation.rollout import PlatformTap, run_episode, to_jsonable
from kvd.phantom import Phantom
from kvd.phantom.geometry import build_vessels
from kvd.phantom.phantom import classify_arch, draw_params, read_meta
from kvd.phantom.pool import PhantomPool, _arch_type_of
from kvd.sim import SimPlatform

#: ``EnvConfig.task.success_region`` values, each reported as ``sr_REGION_T``.
REGIONS = SUCCESS_REGIONS
#: z of a two-sided 95% interval.
Z95 = 1.959963984540054
#: Frame size the shipped YOLOv8 detector needs (``kvd.evaluation.reproduce``).
DETECTOR_FRAME_PX = (2448, 2048)


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a success rate (95% by default); ``(nan, nan)`` for n = 0.

    Written out (statsmodels' ``proportion_confint(method="wilson")`` gives the same) because
    statsmodels is not a kvd dependency: with p = k / n,
    centre = (p + z^2 / 2n) / (1 + z^2 / n) and
    half width = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n).
    """
    if not (0 <= successes <= n):
        raise ValueError(f"wilson_interval needs 0 <= successes <= n, got {successes}, {n}")
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# ----------------------------------------------------------------------------- policies


def policy_paths(source: str | Path, targets: Sequence[str]) -> dict[str, Path]:
    """Which policy serves each target.

    ``source`` is one policy (an exported ``.pt``, an SB3 ``.zip`` or a ``kvd train`` run
    folder), which serves every target when it was trained with ``--target any`` and only its
    own otherwise; or a folder of exported policies, where ``nav_any.pt`` serves every target
    and ``nav_T.pt`` the target T (``nav_any.pt`` first when both are there).

    Raises:
        FileNotFoundError: Nothing there, or no policy for a target.
        ValueError: A single-target policy asked for another target.
    """
    src = Path(source)
    if not src.exists():
        raise FileNotFoundError(f"policy not found: {src}")
    if src.is_dir() and not RunFolder(src).has_config():
        any_file = src / "nav_any.pt"
        out = {}
        for t in targets:
            p = any_file if any_file.is_file() else src / f"nav_{t}.pt"
            if not p.is_file():
                raise FileNotFoundError(
                    f"{src} has neither nav_any.pt nor nav_{t}.pt (a folder of exported "
                    "policies; or give one policy file or run folder)"
                )
            out[t] = p
        return out
    trained = trained_target(src)
    wrong = [t for t in targets if trained != ANY_TARGET and t != trained]
    if wrong:
        raise ValueError(
            f"{src} was trained on {trained} only, not {', '.join(wrong)}: give a policy trained "
            "with --target any, or a folder with nav_T.pt per target"
        )
    return {t: src for t in targets}


def _train_config(source: Path) -> TrainConfig:
    """The training config of a policy file or run folder, without loading its weights."""
    if source.suffix == ".pt":
        import torch

        payload = torch.load(source, map_location="cpu", weights_only=True)
        data = dict(payload.get("config", {})) if isinstance(payload, dict) else {}
        return from_dict(TrainConfig, data)
    folder = RunFolder(source) if source.is_dir() else RunFolder.of_model(source)
    return folder.read_config()


def trained_target(source: str | Path) -> str:
    """The target a policy trained on (``any`` for ``--target any``/``random``)."""
    return _train_config(Path(source)).target


def training_phantoms(config: TrainConfig) -> tuple[tuple[int, int] | None, str]:
    """``(random seeds [low, high) or None, named phantom)`` a ``TrainConfig`` trained on."""
    phantoms = config.env.phantoms
    seeds = phantoms.seeds
    return (None if seeds is None else (int(seeds[0]), int(seeds[1]))), phantoms.name


def check_unseen(policies: Mapping[str, Any], seeds: Iterable[int]) -> None:
    """Refuse evaluation phantoms a policy trained on.

    Args:
        policies: ``name -> LoadedPolicy`` (anything with ``config``).
        seeds: The evaluation's ``Phantom.random`` seeds.

    Raises:
        ValueError: Names the policy, its training seeds (its own and those of the run
            its weights were started from, ``init_from``) and the overlap.
    """
    wanted = sorted(set(int(s) for s in seeds))
    for name, policy in policies.items():
        own, _ = training_phantoms(policy.config)
        for lo, hi in training_seed_ranges(policy.config):
            seen = [s for s in wanted if lo <= s < hi]
            if seen:
                how = "" if (lo, hi) == own else " (by the run its weights were started from)"
                raise ValueError(
                    f"policy {name} was trained on phantoms random:{lo}-{hi} (seeds "
                    f"{lo}-{hi - 1}){how}; {len(seen)} of the evaluation's phantoms are among "
                    f"them (seeds {seen[0]}-{seen[-1]}): evaluate on seeds outside its "
                    "training range"
                )


# ----------------------------------------------------------------------------- phantoms


def arch_type_of_seed(seed: int, pool: Any = None) -> str:
    """Arch type of ``Phantom.random(seed)`` without building its SDF (or from a pool)."""
    if pool is not None and pool.has(seed):
        return _arch_type_of(read_meta(pool.path(seed)))
    params = draw_params(seed)
    if params.bovine:
        return "bovine"
    _, anatomy = build_vessels(params)
    return classify_arch(anatomy["bca_height_lca_diameters"])


def select_seeds(
    first_seed: int,
    n: int,
    arch_types: Sequence[str] | None = None,
    *,
    pool: Any = None,
    limit: int | None = None,
) -> list[int]:
    """The first ``n`` seeds from ``first_seed`` on whose phantoms are of ``arch_types`` (all
    types when None), looking at most ``limit`` seeds far (default: 50 n)."""
    if arch_types is None:
        return list(range(first_seed, first_seed + n))
    bad = set(arch_types) - set(ARCH_TYPES)
    if bad:
        raise ValueError(f"arch types must be some of {ARCH_TYPES}, got {sorted(bad)}")
    out: list[int] = []
    seed = first_seed
    end = first_seed + (limit if limit is not None else 50 * n)
    while len(out) < n and seed < end:
        if arch_type_of_seed(seed, pool) in arch_types:
            out.append(seed)
        seed += 1
    return out


# ----------------------------------------------------------------------------- evaluation


@dataclass
class EpisodeRecord:
    """One test episode on one phantom.

    Attributes:
        seed: The phantom's ``Phantom.random`` seed.
        arch_type: 'I', 'II', 'III' or 'bovine'.
        target: The branch.
        success: Reached within delta.
        steps: Actions taken.
        movement_mm: Total |translation| executed.
        path_length_mm: Length of the BDA-star path at the start (frame plane).
        movement_ratio: ``movement_mm / path_length_mm``.
        retraction_mm: Total backward translation.
        final_distance_mm: Tip-to-target distance at the end.
        trajectory: The saved trajectory (relative to the output folder).
        picture: The failure picture (relative), or None.
        ending: How the episode ended (:data:`ENDINGS`): ``reached``, ``pushed_out`` (a push
            past the movement range's forward end: the wire fed on while the tip stayed, e.g.
            stuck in a wrong branch), ``pulled_out`` (a pull past its backward end) or
            ``timed_out`` (the step limit).
        reached_point: The tip came within delta of the target point at some step (the
            paper's criterion, ``EnvConfig.task.success_region='point'``); None for a trajectory
            recorded before both were measured.
        reached_section: The same for the target's cross-section of the lumen
            (``success_region='section'``). Whichever one the policy's env ends episodes on is
            ``success``; the other is what the same episode shows of it up to its end (exact
            for ``reached_section`` of a ``'point'`` episode, which the section's region
            contains, a lower bound for ``reached_point`` of a ``'section'`` one).
    """

    seed: int
    arch_type: str
    target: str
    success: bool
    steps: int
    movement_mm: float
    path_length_mm: float
    movement_ratio: float
    retraction_mm: float
    final_distance_mm: float
    trajectory: str = ""
    picture: str | None = None
    ending: str = ""
    reached_point: bool | None = None
    reached_section: bool | None = None


def reached(steps: Sequence[dict[str, Any]], region: str) -> bool | None:
    """Whether any step's info says ``success_REGION`` (None when none measured it)."""
    flags = [s.get(f"success_{region}") for s in steps]
    if not flags or any(f is None for f in flags):
        return None
    return bool(any(flags))


#: :attr:`EpisodeRecord.ending` values.
ENDINGS = ("reached", "pushed_out", "pulled_out", "timed_out")


def episode_ending(success: bool, last_step: dict[str, Any]) -> str:
    """How an episode ended (:data:`ENDINGS`), from its last step's info."""
    if success:
        return "reached"
    if last_step.get("out_of_range"):
        return (
            "pushed_out"
            if float(last_step.get("commanded_translation_mm", 0.0)) > 0
            else "pulled_out"
        )
    return "timed_out"


@dataclass
class GeneralizationReport:
    """Every episode of an evaluation on random phantoms, and what it ran with."""

    records: list[EpisodeRecord] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)

    def select(
        self, target: str | None = None, arch_type: str | None = None
    ) -> list[EpisodeRecord]:
        return [
            r
            for r in self.records
            if (target is None or r.target == target)
            and (arch_type is None or r.arch_type == arch_type)
        ]

    @staticmethod
    def rate(records: Sequence[EpisodeRecord]) -> tuple[int, int, float, float, float]:
        """``(successes, n, sr, wilson low, wilson high)``."""
        k, n = sum(r.success for r in records), len(records)
        lo, hi = wilson_interval(k, n)
        return k, n, (k / n if n else math.nan), lo, hi

    def summary(self) -> dict[str, Any]:
        """SR, interval, efficiency and failures per target and per arch type."""
        out: dict[str, Any] = {"targets": {}, "arch_types": {}}
        for t in dict.fromkeys(r.target for r in self.records):
            recs = self.select(target=t)
            k, n, sr, lo, hi = self.rate(recs)
            out["targets"][t] = {
                "successes": k,
                "n": n,
                "sr": sr,
                "wilson_low": lo,
                "wilson_high": hi,
                "movement_mm": _mean(r.movement_mm for r in recs),
                "path_length_mm": _mean(r.path_length_mm for r in recs),
                "movement_ratio": _mean(r.movement_ratio for r in recs),
                "retraction_mm": _mean(r.retraction_mm for r in recs),
                "steps": _mean(r.steps for r in recs),
                **{f"sr_{region}": _reached_rate(recs, region) for region in REGIONS},
                "failed_seeds": [r.seed for r in recs if not r.success],
                "failure_endings": {
                    e: n
                    for e in ENDINGS[1:]
                    if (n := sum(r.ending == e for r in recs if not r.success))
                },
            }
        for a in ARCH_TYPES:
            recs = self.select(arch_type=a)
            if recs:
                k, n, sr, lo, hi = self.rate(recs)
                phantoms = len({r.seed for r in recs})
                out["arch_types"][a] = {
                    "successes": k,
                    "n": n,
                    "phantoms": phantoms,
                    "sr": sr,
                    "wilson_low": lo,
                }
        return out

    def lines(self) -> list[str]:
        """``key: value`` lines (what ``benchmarks.generalization`` prints)."""
        s = self.summary()
        out = []
        for t, v in s["targets"].items():
            out.append(f"sr_{t}: {v['sr']:.3f}")
        for region in REGIONS:
            for t, v in s["targets"].items():
                if math.isfinite(v[f"sr_{region}"]):
                    out.append(f"sr_{region}_{t}: {v[f'sr_{region}']:.3f}")
        for t, v in s["targets"].items():
            out.append(f"sr_low_{t}: {v['wilson_low']:.3f}")
            out.append(f"sr_high_{t}: {v['wilson_high']:.3f}")
        for a, v in s["arch_types"].items():
            out.append(f"sr_type_{a}: {v['sr']:.3f}")
            out.append(f"n_type_{a}: {v['n']}")
        for t, v in s["targets"].items():
            out.append(f"movement_mm_{t}: {v['movement_mm']:.1f}")
            out.append(f"path_length_mm_{t}: {v['path_length_mm']:.1f}")
            out.append(f"movement_ratio_{t}: {v['movement_ratio']:.2f}")
            out.append(f"retraction_mm_{t}: {v['retraction_mm']:.1f}")
        for t, v in s["targets"].items():
            out.append(f"failed_{t}: {' '.join(map(str, v['failed_seeds'])) or '-'}")
            ends = v["failure_endings"]
            out.append(f"failed_{t}_by: {' '.join(f'{e}={n}' for e, n in ends.items()) or '-'}")
        return out

    def markdown(self) -> str:
        """Tables: per target (SR with its Wilson interval, efficiency), per arch type."""
        s = self.summary()
        m = self.meta
        head = (
            f"# {m.get('policy', '?')} on {m.get('phantoms', '?')}\n\n"
            f"{m.get('tip', '?')} tip, {m.get('segmenter', '?')} segmentation, one "
            f"deterministic episode per phantom and target (episode seed "
            f"{m.get('episode_seed', '?')}). SR by the policy's own success region; point / "
            "section: the share whose tip came within delta of the target point (the paper) / "
            "of the target's cross-section of the lumen.\n\n"
        )
        rows = [
            "| target | SR % | 95% CI (Wilson) | point / section % | movement mm | BDA-star path mm "
            "| movement / path | retraction mm | steps |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for t, v in s["targets"].items():
            regions = " / ".join(
                "-" if math.isnan(v[f"sr_{g}"]) else f"{100 * v[f'sr_{g}']:.1f}" for g in REGIONS
            )
            rows.append(
                f"| {t} | {100 * v['sr']:.1f} ({v['successes']}/{v['n']}) | "
                f"{100 * v['wilson_low']:.1f}-{100 * v['wilson_high']:.1f} | {regions} | "
                f"{v['movement_mm']:.0f} | {v['path_length_mm']:.0f} | "
                f"{v['movement_ratio']:.2f} | {v['retraction_mm']:.1f} | {v['steps']:.1f} |"
            )
        rows += [
            "",
            "| arch type | phantoms | SR % (all targets) | 95% CI low |",
            "|---|---|---|---|",
        ]
        for a, v in s["arch_types"].items():
            rows.append(
                f"| {a} | {v['phantoms']} | {100 * v['sr']:.1f} ({v['successes']}/{v['n']}) | "
                f"{100 * v['wilson_low']:.1f} |"
            )
        fails = []
        for t, v in s["targets"].items():
            if v["failed_seeds"]:
                ends = ", ".join(
                    f"{e.replace('_', ' ')} {n}" for e, n in v["failure_endings"].items()
                )
                fails.append(f"- {t}: {' '.join(map(str, v['failed_seeds']))} ({ends})")
        tail = (
            "\n\nFailed phantom seeds (pictures in failures/):\n" + "\n".join(fails)
            if fails
            else ""
        )
        return head + "\n".join(rows) + tail + "\n"

    def save(self, out_dir: str | Path) -> tuple[Path, Path]:
        """Write ``report.json`` (meta, summary, every episode) and ``report.md``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        data = {
            "meta": self.meta,
            "summary": self.summary(),
            "episodes": [asdict(r) for r in self.records],
        }
        # report.md first: report.json is the done marker a resumed selection trusts.
        md = atomic.write_text(out / "report.md", self.markdown())
        j = atomic.write_json(out / "report.json", to_jsonable(data), indent=1)
        return j, md


def _reached_rate(records: Sequence[EpisodeRecord], region: str) -> float:
    """Share of ``records`` that reached the target by ``region`` (nan if any is unmeasured)."""
    flags = [getattr(r, f"reached_{region}") for r in records]
    if not flags or any(f is None for f in flags):
        return math.nan
    return float(np.mean(flags))


def _mean(values: Iterable[float]) -> float:
    a = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(a)) if a else math.nan


def evaluate_on_phantoms(
    policy_files: Mapping[str, str | Path],
    seeds: Sequence[int],
    out_dir: str | Path,
    *,
    tip: str = "oracle",
    segmenter: str = "oracle",
    episode_seed: int = 0,
    pool_dir: str | Path | None = None,
    success_region: str | None = "section",
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> GeneralizationReport:
    """Test policies on ``Phantom.random(seed)`` for each seed: one deterministic episode per
    phantom and target (reset seed ``episode_seed``).

    Writes under ``out_dir``: ``trajectories/SEED_TARGET.json`` for every episode,
    ``failures/SEED_TARGET.png`` for every failed one (the tip trajectory and the BDA-star
    path over the first frame), ``report.json`` and ``report.md``.

    Args:
        policy_files: ``target -> policy`` (:func:`policy_paths`); the targets tested.
        seeds: Phantom seeds; none may be a training phantom of a policy.
        out_dir: Output folder.
        tip: ``"oracle"`` or ``"detector"`` (YOLOv8 + tracker on 2448x2048 frames).
        segmenter: ``"oracle"`` (the sim's lumen mask) or ``"frunet"`` (the shipped FR-UNet).
        episode_seed: Reset seed of every episode (start rotation, jitter, sensor noise).
        pool_dir: Load the phantoms from this pool (built there when missing); None builds
            them in memory.
        success_region: What ends an episode (``EnvConfig.task.success_region``): ``'section'``
            (default: the count away from the training phantom, issue 32's decision),
            ``'point'`` or None (the policy's own). Both are reported either way; ``'point'``
            gives both exactly for any policy (the section contains the point, so a ``'point'``
            episode is the ``'section'`` one up to its first step there).
        progress: A tqdm bar over the phantoms.
        log: Called with a line per failed episode (None: quiet).

    Raises:
        ValueError: Bad options, or a phantom a policy trained on (:func:`check_unseen`).
    """
    from tqdm import tqdm

    from kvd.agents.loading import load_policy, make_run_env  # torch and SB3

    if tip not in ("oracle", "detector"):
        raise ValueError(f"tip must be 'oracle' or 'detector', got {tip!r}")
    if segmenter not in ("oracle", "frunet"):
        raise ValueError(f"segmenter must be 'oracle' or 'frunet', got {segmenter!r}")
    if success_region is not None and success_region not in REGIONS:
        raise ValueError(f"success_region must be None or one of {REGIONS}, got {success_region!r}")
    bad = [t for t in policy_files if t not in TARGETS]
    if not policy_files or bad:
        raise ValueError(f"targets must be some of {TARGETS}, got {list(policy_files)}")
    if not seeds:
        raise ValueError("no phantom seeds to evaluate on")
    loaded: dict[str, Any] = {}
    for name in dict.fromkeys(str(v) for v in policy_files.values()):
        loaded[name] = load_policy(name)
    check_unseen(loaded, seeds)
    out = Path(out_dir)
    (out / "trajectories").mkdir(parents=True, exist_ok=True)
    seg_weights = None
    if segmenter == "frunet":
        from kvd.perception.segmentation.infer import DEFAULT_WEIGHTS

        seg_weights = str(DEFAULT_WEIGHTS)
    pool = None
    if pool_dir is not None:
        pool = PhantomPool(pool_dir)
    report = GeneralizationReport(
        meta={
            "policies": {t: str(p) for t, p in policy_files.items()},
            "policy": ", ".join(dict.fromkeys(str(p) for p in policy_files.values())),
            "seeds": list(map(int, seeds)),
            "phantoms": f"{len(seeds)} random phantoms (seeds {min(seeds)}-{max(seeds)})",
            "tip": tip,
            "segmenter": segmenter,
            "episode_seed": episode_seed,
            "success_region": success_region or "the policy's",
        }
    )
    # One env per (phantom, policy): targets switch by reset option, so an any-target policy
    # loads its encoder, detector and segmenter once per phantom.
    by_policy: dict[str, list[str]] = {}
    for t, file in policy_files.items():
        by_policy.setdefault(str(file), []).append(t)
    bar = tqdm(list(seeds), desc="phantoms", unit="phantom", disable=not progress)
    for seed in bar:
        phantom = pool.load(int(seed)) if pool is not None else Phantom.random(int(seed))
        arch = phantom.arch_type
        for path, targets in by_policy.items():
            policy = loaded[path]
            env_cfg = policy.config.env
            w, h = env_cfg.camera.render_width_px, env_cfg.camera.render_height_px
            if tip == "detector" and w < DETECTOR_FRAME_PX[0]:
                w, h = DETECTOR_FRAME_PX
            tap = PlatformTap(
                SimPlatform(phantom, camera=sim_camera(env_cfg, w, h), limits=env_cfg.task.limits)
            )
            region: dict[str, Any] = (
                {} if success_region is None else {"success_region": success_region}
            )
            env = make_run_env(
                policy,
                tap,
                target=targets[0],
                tip_source=tip,
                segmenter_weights=seg_weights,
                **region,
            )
            try:
                for target in targets:
                    first: dict[str, Any] = {}

                    def on_reset(
                        traj: Any, frame: Any, first: dict = first, un: Any = env.unwrapped
                    ) -> None:
                        first["frame"] = frame
                        first["path"] = np.asarray(un.path.resampled_px)

                    traj = run_episode(
                        env,
                        policy,
                        seed=episode_seed,
                        on_reset=on_reset,
                        options={"target": target},
                        meta={
                            "policy": path,
                            "phantom_seed": int(seed),
                            "arch_type": arch,
                            "target": target,
                        },
                    )
                    name = f"{int(seed):05d}_{target}"
                    traj.save(out / "trajectories" / f"{name}.json")
                    m = episode_metrics(traj)
                    length = float(traj.reset_info.get("path_length_mm") or math.nan)
                    last = traj.steps[-1] if traj.steps else traj.reset_info
                    rec = EpisodeRecord(
                        seed=int(seed),
                        arch_type=arch,
                        target=target,
                        success=bool(m.success),
                        steps=int(m.episode_length),
                        movement_mm=float(m.movement_distance_mm),
                        path_length_mm=length,
                        movement_ratio=float(m.movement_distance_mm) / length
                        if length > 0
                        else math.nan,
                        retraction_mm=float(m.retracement_distance_mm),
                        final_distance_mm=float(last.get("distance_to_target_mm") or math.nan),
                        trajectory=f"trajectories/{name}.json",
                        ending=episode_ending(bool(m.success), last),
                        reached_point=reached(traj.steps, "point"),
                        reached_section=reached(traj.steps, "section"),
                    )
                    if not rec.success:
                        pic = plot_trajectories(
                            {name: [traj]},
                            first.get("frame"),
                            out / "failures" / f"{name}.png",
                            title=f"{phantom.name} {target}: {rec.final_distance_mm:.0f} mm short, "
                            f"{rec.steps} steps",
                            paths_px={name: first.get("path", np.zeros((0, 2)))},
                        )
                        rec.picture = str(pic.relative_to(out))
                        if log is not None:
                            log(
                                f"seed {seed} ({arch}) {target}: not reached ({rec.final_distance_mm:.1f} mm short)"
                            )
                    report.records.append(rec)
            finally:
                env.close()
        done = report.records
        bar.set_postfix(reached=f"{sum(r.success for r in done)}/{len(done)}")
    report.save(out)
    return report
