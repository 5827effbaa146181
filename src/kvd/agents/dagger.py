"""DAgger: the privileged lookahead planner distilled into a policy (``algorithm: dagger``).

Ross, Gordon and Bagnell (2011): roll the current student out in the training env (the
planner's action executed instead with probability ``beta``; round 0 is the planner alone),
label every visited state with the planner's action (:class:`kvd.experts.lookahead.
LookaheadPlanner`: it reads the simulator's ground truth, so it can label any state, wrong
branches included), aggregate the labels of all rounds, and retrain the student's actor by
supervised regression on them. The student is an SB3 SAC model of the run's variant, so its
checkpoints load, export, fine-tune (``run.init_from``) and are chosen (``kvd select-checkpoint``)
like those of ``kvd train``'s SAC runs; only its actor is trained here.

Run folder (:class:`kvd.agents.run_folder.RunFolder`): the round's labels in
``dagger/round_K.npz`` (each episode's outcome in ``round_K.json``), progress in
``dagger/progress.json``, the student after round K as
``checkpoints/sac_N_steps.zip`` (N: labelled steps so far) with its evaluation in
``eval/evaluations.npz``; a killed run resumes after its last finished round.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from kvd.agents.envs import PlatformFactory, make_env
from kvd.agents.policies import ProjectedFeatures
from kvd.agents.run_folder import RunFolder
from kvd.agents.safe_load import load_sac
from kvd.atomic import atomic_write, write_bytes, write_json
from kvd.config import TrainConfig, from_dict, to_dict
from kvd.constants import RAY_INSTALL, THREAD_ENV
from kvd.experts.lookahead import LookaheadConfig, LookaheadPlanner
from kvd.seeds import EXPERT_EPISODE_SEED, TRAINING_EVAL_EPISODE_SEED

#: A round's episode i has the reset seed ``EXPERT_EPISODE_SEED + run seed * RUN_SEED_STRIDE +
#: round * ROUND_SEED_STRIDE + i``: runs of different seeds share no episode (at most 100
#: rounds of at most 10_000 episodes, ``kvd.config.DAggerConfig``).
ROUND_SEED_STRIDE = 10_000
RUN_SEED_STRIDE = 100 * ROUND_SEED_STRIDE


def round_seeds(config: TrainConfig, round_index: int) -> list[int]:
    """Reset seeds of a round's episodes (``kvd.seeds``: expert-labelled rollouts)."""
    base = EXPERT_EPISODE_SEED + config.run.seed * RUN_SEED_STRIDE + round_index * ROUND_SEED_STRIDE
    return [base + i for i in range(config.dagger.episodes)]


def planner_of(config: TrainConfig) -> LookaheadPlanner:
    """The run's teacher."""
    try:
        return LookaheadPlanner(LookaheadConfig(**config.dagger.planner))
    except TypeError as exc:
        raise ValueError(f"dagger.planner: {exc}") from None


def label_episodes(
    config: TrainConfig,
    seeds: list[int],
    beta: float,
    student_zip: str | None,
    platform_factory: PlatformFactory | None = None,
) -> dict[str, Any]:
    """Roll episodes out and label every state with the planner's action.

    Args:
        config: The run (its env: phantoms, randomization, task).
        seeds: Reset seeds, one episode each.
        beta: Probability of executing the planner's action (else the student's).
        student_zip: The student's SB3 zip; None: the planner drives alone.
        platform_factory: Platform builder (tests); None: the sim.

    Returns:
        ``obs`` (N, d) float32, ``actions`` (N, 2) float32 (the planner's), ``executed``
        (N,) bool (the planner's action was the one executed), ``episode`` (N,) int, and
        ``episodes``: one summary dict per episode.
    """

    torch.set_num_threads(1)
    env = make_env(config, platform_factory=platform_factory)
    student = None if student_zip is None else load_sac(student_zip, device="cpu")
    planner = planner_of(config)
    obs_rows: list[np.ndarray] = []
    labels: list[np.ndarray] = []
    executed: list[bool] = []
    episode: list[int] = []
    summaries: list[dict[str, Any]] = []
    task = config.env.task
    for seed in seeds:
        rng = np.random.default_rng(seed)
        obs, info = env.reset(seed=seed)
        nav: Any = env.unwrapped
        done, steps, ret = False, 0, 0.0
        while not done:
            label = planner.act(
                nav.platform,
                nav.target_name,
                limits=task.limits,
                steps_left=task.max_episode_steps - steps,
                region=task.success_region or "section",  # resolved by EnvConfig
            )
            teacher = student is None or rng.random() < beta
            action = (
                label if teacher or student is None else student.predict(obs, deterministic=True)[0]
            )
            obs_rows.append(np.asarray(obs, dtype=np.float32).reshape(-1))
            labels.append(np.asarray(label, dtype=np.float32))
            executed.append(bool(teacher))
            episode.append(int(seed))
            obs, reward, terminated, truncated, info = env.step(action)
            ret += float(reward)
            steps += 1
            done = bool(terminated or truncated)
        summaries.append(
            {
                "seed": int(seed),
                "target": info.get("target", nav.target_name),
                "phantom_seed": nav.phantom_seed,
                "success": bool(info.get("is_success", False)),
                "steps": steps,
                "return": ret,
            }
        )
    env.close()
    return {
        "obs": np.asarray(obs_rows, dtype=np.float32),
        "actions": np.asarray(labels, dtype=np.float32).reshape(-1, 2),
        "executed": np.asarray(executed, dtype=bool),
        "episode": np.asarray(episode, dtype=np.int64),
        "episodes": summaries,
    }


def _label_worker(job: tuple[dict[str, Any], list[int], float, str | None]) -> dict[str, Any]:
    data, seeds, beta, student = job
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return label_episodes(from_dict(TrainConfig, data), seeds, beta, student)


def _ray_label_worker(
    data: dict[str, Any], seeds: list[int], beta: float, student: bytes | None
) -> dict[str, Any]:
    """A Ray task: the student travels as the zip's bytes (a node may not see this
    machine's files); the phantoms are built on the node from their seeds."""
    if student is None:
        return _label_worker((data, seeds, beta, None))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "student.zip"
        write_bytes(path, student)
        return _label_worker((data, seeds, beta, str(path)))


def _collect_with_ray(
    config: TrainConfig, jobs: list[tuple[dict[str, Any], list[int], float, str | None]], bar: Any
) -> list[dict[str, Any]]:
    """The jobs as Ray tasks (one CPU each, at most ``dagger.workers`` at once), in order."""
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError(
            f"dagger.backend ray needs Ray, which is not installed: {RAY_INSTALL}"
        ) from exc
    if not ray.is_initialized():
        address = config.dagger.ray_address or os.environ.get("RAY_ADDRESS") or "local"
        ray.init(address=address, log_to_driver=False, include_dashboard=False)
    remote = ray.remote(_ray_label_worker).options(num_cpus=1, runtime_env={"env_vars": THREAD_ENV})
    student = None if jobs[0][3] is None else Path(jobs[0][3]).read_bytes()
    student_ref: Any = None if student is None else ray.put(student)  # once, not per task
    results: dict[int, dict[str, Any]] = {}
    queue = list(enumerate(jobs))
    running: dict[Any, int] = {}
    while queue or running:
        while queue and len(running) < config.dagger.workers:
            i, (data, seeds, beta, _) = queue.pop(0)
            running[remote.remote(data, seeds, beta, student_ref)] = i
        ready, _ = ray.wait(list(running), num_returns=1)
        for ref in ready:
            part = ray.get(ref)
            results[running.pop(ref)] = part
            bar.update(len(part["episodes"]))
    return [results[i] for i in range(len(jobs))]


def collect_round(
    config: TrainConfig,
    round_index: int,
    student_zip: str | None,
    *,
    platform_factory: PlatformFactory | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """One round's labelled episodes, on ``dagger.workers`` processes or as Ray tasks
    (``dagger.backend``; in this process with one local worker or a test platform). The
    labels do not depend on where they were collected."""
    seeds = round_seeds(config, round_index)
    beta = config.dagger.beta_of(round_index) if student_zip is not None else 1.0
    workers = min(config.dagger.workers, len(seeds))
    ray = config.dagger.backend == "ray"
    if platform_factory is not None or (workers <= 1 and not ray):
        parts = [label_episodes(config, seeds, beta, student_zip, platform_factory)]
    else:
        # Episodes in chunks of about two per job, so the bar moves and the cores stay busy.
        chunks = [seeds[i : i + 2] for i in range(0, len(seeds), 2)]
        jobs = [(to_dict(config), c, beta, student_zip) for c in chunks]
        desc = f"round {round_index} labels"
        with tqdm(total=len(seeds), desc=desc, disable=not progress) as bar:
            if ray:
                parts = _collect_with_ray(config, jobs, bar)
            else:
                ctx = multiprocessing.get_context("spawn")  # no forked torch / numba threads
                parts = []
                with ctx.Pool(workers) as pool:
                    for part in pool.imap(_label_worker, jobs):
                        parts.append(part)
                        bar.update(len(part["episodes"]))
    return {
        "obs": np.concatenate([p["obs"] for p in parts]),
        "actions": np.concatenate([p["actions"] for p in parts]),
        "executed": np.concatenate([p["executed"] for p in parts]),
        "episode": np.concatenate([p["episode"] for p in parts]),
        "episodes": [e for p in parts for e in p["episodes"]],
    }


def fit_actor(model: Any, obs: np.ndarray, actions: np.ndarray, config: TrainConfig) -> float:
    """Regress the actor's deterministic action on the labels (MSE in [-1, 1]^2); a feature
    projection not yet fitted is fitted on ``obs`` first. Returns the last epoch's mean loss."""
    d = config.dagger
    policy = model.policy
    for m in policy.modules():  # actor, critics and target critics: the same map
        if isinstance(m, ProjectedFeatures) and not m.fitted:
            m.fit(obs)
    actor = policy.actor
    optimizer = torch.optim.Adam(actor.parameters(), lr=d.learning_rate)
    x = torch.as_tensor(obs, dtype=torch.float32, device=model.device)
    y = torch.as_tensor(actions, dtype=torch.float32, device=model.device)
    gen = torch.Generator().manual_seed(config.run.seed)
    policy.set_training_mode(True)
    loss_mean = float("nan")
    for _ in range(d.epochs):
        order = torch.randperm(len(x), generator=gen)
        total, n = 0.0, 0
        for i in range(0, len(x), d.batch_size):
            idx = order[i : i + d.batch_size]
            pred = actor(x[idx], deterministic=True)
            loss = torch.nn.functional.mse_loss(pred, y[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += float(loss.detach()) * len(idx)
            n += len(idx)
        loss_mean = total / max(n, 1)
    policy.set_training_mode(False)
    return loss_mean


def evaluate_student(
    model: Any, config: TrainConfig, platform_factory: PlatformFactory | None = None
) -> tuple[list[float], list[int], list[bool]]:
    """``run.eval_episodes`` deterministic episodes of the student (episode seeds of the
    evaluations during training, ``kvd.seeds``): returns, lengths, successes."""
    env = make_env(config, platform_factory=platform_factory)
    rewards, lengths, successes = [], [], []
    for i in range(config.run.eval_episodes):
        obs, _ = env.reset(seed=TRAINING_EVAL_EPISODE_SEED + config.run.seed + i)
        done, total, steps = False, 0.0, 0
        info: dict[str, Any] = {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, r, term, trunc, info = env.step(action)
            total += float(r)
            steps += 1
            done = bool(term or trunc)
        rewards.append(total)
        lengths.append(steps)
        successes.append(bool(info.get("is_success", False)))
    env.close()
    return rewards, lengths, successes


def _round_file(folder: RunFolder, k: int) -> Path:
    return folder.root / "dagger" / f"round_{k}.npz"


def _progress_file(folder: RunFolder) -> Path:
    return folder.root / "dagger" / "progress.json"


def train_dagger(
    config: TrainConfig,
    folder: RunFolder,
    *,
    resume: bool,
    model: Any,
    platform_factory: PlatformFactory | None = None,
) -> tuple[Any, int | None]:
    """The rounds of a DAgger run into ``folder`` (its config already written), training
    ``model`` (a fresh SB3 SAC of the run's variant, or the one to resume). Returns the model
    and the labelled steps resumed from (None: a fresh run).

    A resumed run continues after its last finished round (``dagger/progress.json``), with
    the labels of every round so far.
    """
    run, d = config.run, config.dagger
    (folder.root / "dagger").mkdir(parents=True, exist_ok=True)
    done: list[dict[str, Any]] = []
    resumed_from = None
    if resume and _progress_file(folder).is_file():
        done = json.loads(_progress_file(folder).read_text(encoding="utf-8"))["rounds"]
        if done:
            last = done[-1]
            saved = load_sac(folder.checkpoint_model(last["timesteps"]), device=model.device)
            model.policy.load_state_dict(saved.policy.state_dict())
            model.num_timesteps = int(last["timesteps"])
            resumed_from = int(last["timesteps"])
    evaluations: dict[str, list[Any]] = {
        "timesteps": [],
        "results": [],
        "ep_lengths": [],
        "successes": [],
    }
    if resume and folder.evaluations.is_file():
        with np.load(folder.evaluations) as f:
            keep = f["timesteps"] <= (resumed_from or 0)
            for key in evaluations:
                evaluations[key] = f[key][keep].tolist()
    student_zip = str(folder.checkpoint_model(done[-1]["timesteps"])) if done else None
    for k in range(len(done), d.rounds):
        data = collect_round(
            config, k, student_zip, platform_factory=platform_factory, progress=run.progress
        )
        with atomic_write(_round_file(folder, k)) as handle:
            np.savez_compressed(
                handle,
                obs=data["obs"],
                actions=data["actions"],
                executed=data["executed"],
                episode=data["episode"],
            )
        # Each episode's outcome (target, phantom, success, steps): what the round's misses were.
        write_json(_round_file(folder, k).with_suffix(".json"), data["episodes"], indent=1)
        obs, actions = _aggregate(folder, k)
        loss = fit_actor(model, obs, actions, config)
        model.num_timesteps = int(len(obs))
        ckpt = folder.checkpoint_model(model.num_timesteps)
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(ckpt) as handle:
            model.save(handle)
        student_zip = str(ckpt)
        record: dict[str, Any] = {
            "round": k,
            "beta": d.beta_of(k) if k else 1.0,
            "timesteps": model.num_timesteps,
            "labels": int(len(obs)),
            "loss": loss,
            "rollout_success": float(np.mean([e["success"] for e in data["episodes"]])),
            "rollout_steps": float(np.mean([e["steps"] for e in data["episodes"]])),
        }
        if run.eval_every and run.eval_episodes:
            rewards, lengths, successes = evaluate_student(model, config, platform_factory)
            evaluations["timesteps"].append(model.num_timesteps)
            evaluations["results"].append(rewards)
            evaluations["ep_lengths"].append(lengths)
            evaluations["successes"].append(successes)
            folder.eval_dir.mkdir(parents=True, exist_ok=True)
            with atomic_write(folder.evaluations) as handle:
                arrays = {key: np.asarray(v) for key, v in evaluations.items()}
                np.savez(handle, **arrays)  # type: ignore[arg-type]
            record["eval_success"] = float(np.mean(successes))
        done.append(record)
        write_json(_progress_file(folder), {"rounds": done}, indent=1)
        if run.progress:
            extra = (
                f", eval success {record['eval_success']:.0%}" if "eval_success" in record else ""
            )
            print(
                f"dagger round {k}: {record['labels']} labels, loss {loss:.4f}, rollouts "
                f"reached {record['rollout_success']:.0%} (beta {record['beta']:.2f}){extra}"
            )
    return model, resumed_from


def _aggregate(folder: RunFolder, upto: int) -> tuple[np.ndarray, np.ndarray]:
    obs, actions = [], []
    for k in range(upto + 1):
        with np.load(_round_file(folder, k)) as f:
            obs.append(f["obs"])
            actions.append(f["actions"])
    return np.concatenate(obs), np.concatenate(actions)
