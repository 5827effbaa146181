"""Testing a trained policy as the paper does: N deterministic episodes, Table I metrics, files."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from kvd.atomic import write_json, write_text
from kvd.config import EnvConfig
from kvd.constants import TARGETS
from kvd.envs import sim_camera
from kvd.evaluation.metrics import episode_metrics, summarize
from kvd.evaluation.rollout import PlatformTap, Trajectory, run_episode, to_jsonable
from kvd.evaluation.tables import metrics_table
from kvd.phantom import Phantom
from kvd.sim import SimPlatform

PlatformFactory = Callable[[], Any]


#: The shipped tip detector is accurate (~1 px) on full-resolution 2448x2048 frames; on
#: 1224 px frames it now and then jumps to other wire features, below ~800 px it misses.
DETECTOR_FRAME_PX = (2448, 2048)


def sim_platform(env_cfg: EnvConfig, tip: str = "oracle") -> SimPlatform:
    """The sim platform a policy trained on: the env config's phantom, camera and range
    (rendered at least at the detector's frame size when the detector finds the tip)."""
    w, h = env_cfg.camera.render_width_px, env_cfg.camera.render_height_px
    if tip == "detector" and w < DETECTOR_FRAME_PX[0]:
        w, h = DETECTOR_FRAME_PX
    camera = sim_camera(env_cfg, w, h)
    return SimPlatform(
        Phantom.named(env_cfg.phantoms.name), camera=camera, limits=env_cfg.task.limits
    )


def evaluate_policy(
    policy_path: str | Path,
    out_dir: str | Path,
    *,
    target: str | None = None,
    episodes: int = 20,
    tip: str = "oracle",
    first_seed: int = 0,
    platform_factory: PlatformFactory | None = None,
    progress: bool = True,
    binned_noise: bool | None = None,
    device: str = "cpu",
    segmenter: str = "oracle",
    success_region: str | None = None,
) -> dict[str, Any]:
    """Test a trained policy: ``episodes`` deterministic episodes with reset seeds
    ``first_seed .. first_seed + episodes - 1`` on the platform it trained on.

    Writes under ``out_dir``: ``metrics.json`` (summary, per-episode metrics, meta),
    ``metrics.md`` (markdown table), ``trajectories/episode_NNN.json`` and ``background.png``
    (the first camera frame, for the trajectory figure).

    Args:
        policy_path: ``kvd train`` run folder or model zip.
        out_dir: Output folder.
        target: ``LSA``/``LCA``/``BCA``; None: the policy's training target.
        episodes: Test episodes (paper: 20).
        tip: ``"oracle"`` (sim ground truth, fast) or ``"detector"`` (YOLOv8 + tracker).
        first_seed: Reset seed of the first episode.
        platform_factory: Builds the platform (tests: a fake); None: the sim of the policy's
            env config (phantom, camera size, movement range).
        progress: Show a tqdm bar over the episodes.
        binned_noise: Sim camera noise binned from the full-resolution sensor
            (``EnvConfig.camera.binned_noise``) or not; None: as the policy trained.
        device: Torch device of the policy, encoder and perception networks (resolved,
            :func:`kvd.device.resolve_device`).
        segmenter: ``"oracle"`` (the sim's lumen mask) or ``"frunet"`` (the shipped FR-UNet).
        success_region: What ends an episode (``EnvConfig.task.success_region``); None: the
            policy's own.

    Returns:
        The summary written to ``metrics.json``.

    Raises:
        ValueError: Bad ``tip``/``episodes``/``segmenter``/target, or an any-target policy
            evaluated without ``target``.
    """
    from tqdm import tqdm

    from kvd.agents.loading import load_policy, make_run_env  # torch and SB3

    if tip not in ("oracle", "detector"):
        raise ValueError(f"evaluate_policy: tip must be 'oracle' or 'detector', got {tip!r}")
    if segmenter not in ("oracle", "frunet"):
        raise ValueError(
            f"evaluate_policy: segmenter must be 'oracle' or 'frunet', got {segmenter!r}"
        )
    if not (isinstance(episodes, int) and episodes >= 1):
        raise ValueError(f"evaluate_policy: episodes must be an int >= 1, got {episodes!r}")
    policy = load_policy(policy_path, device)
    tc = policy.config
    target = target or (tc.target if tc.target in TARGETS else None)
    if target not in TARGETS:
        raise ValueError(
            f"evaluate_policy: target must be one of {TARGETS}, got {target!r} (an any-target "
            "policy needs a target)"
        )
    env_cfg = tc.env
    if binned_noise is not None:
        env_cfg = env_cfg.replace(camera={"binned_noise": binned_noise})
    platform = platform_factory() if platform_factory is not None else sim_platform(env_cfg, tip)
    tap = PlatformTap(platform)
    seg_weights = None
    if segmenter == "frunet":
        from kvd.perception.segmentation.infer import DEFAULT_WEIGHTS

        seg_weights = str(DEFAULT_WEIGHTS)
    region: dict[str, Any] = {} if success_region is None else {"success_region": success_region}
    env = make_run_env(
        policy,
        tap,
        device=device,
        target=target,
        tip_source=tip,
        segmenter_weights=seg_weights,
        **region,
    )
    out = Path(out_dir)
    (out / "trajectories").mkdir(parents=True, exist_ok=True)
    meta = {
        "policy": str(policy_path),
        "model_path": str(policy.model_path),
        "num_timesteps": int(policy.model.num_timesteps),
        "variant": tc.variant.name,
        "trained_target": tc.target,
        "target": target,
        "tip": tip,
        "segmenter": segmenter,
        "binned_noise": env_cfg.camera.binned_noise,
        "success_region": env.unwrapped.config.task.success_region,
        "seeds": [first_seed, first_seed + episodes - 1],
    }

    def save_background(traj: Trajectory, frame: np.ndarray | None) -> None:
        if frame is not None and not (out / "background.png").exists():
            import cv2

            cv2.imwrite(str(out / "background.png"), frame)

    trajs: list[Trajectory] = []
    bar = tqdm(range(episodes), desc=f"test {tc.variant.name} {target}", disable=not progress)
    try:
        for i in bar:
            seed = first_seed + i
            traj = run_episode(
                env, policy, seed=seed, on_reset=save_background, meta={**meta, "seed": seed}
            )
            traj.save(out / "trajectories" / f"episode_{i:03d}.json")
            trajs.append(traj)
            bar.set_postfix(reached=f"{sum(t.success for t in trajs)}/{len(trajs)}")
    finally:
        env.close()
    summary = summarize([episode_metrics(t) for t in trajs])
    summary["meta"] = meta
    write_json(out / "metrics.json", to_jsonable(summary), indent=1)
    title = f"# {tc.variant.name} on {target} ({tip} tip, {episodes} episodes)\n\n"
    write_text(out / "metrics.md", title + metrics_table(summary))
    return summary


def load_trajectories(test_dir: str | Path) -> list[Trajectory]:
    """The episodes an evaluation wrote (``trajectories/episode_*.json``), in order."""
    files = sorted((Path(test_dir) / "trajectories").glob("episode_*.json"))
    return [Trajectory.load(f) for f in files]
