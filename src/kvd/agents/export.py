"""Export a trained SAC policy as a small file (the actor only), and load it back.

A ``kvd train`` run leaves SB3 zips with both critics, their targets and the Adam states:
~5x the actor, and float32. Test mode needs only the actor's deterministic action, so the
exported file holds the actor's weights (float16 by default: ~0.8 MB for the 1295-d
``kvd+state`` input), the run's config and where it came from. That is what kvd
ships for ``kvd demo`` and what ``kvd run --policy FILE.pt`` accepts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kvd.agents.policies import policy_kwargs
from kvd.atomic import check_zip, torch_save
from kvd.config import TrainConfig, from_dict, to_dict
from kvd.envs.observables import entry_names

FORMAT = "kvd-policy-v1"


@dataclass
class ExportedPolicy:
    """The actor of a SAC policy, ready for deterministic (or sampled) actions.

    Attributes:
        policy: The SB3 ``SACPolicy`` holding the actor weights (critics left untrained).
        num_timesteps: Env steps the policy was trained for.
        source: Where it was exported from (run folder / zip).
        evaluation: What the export recorded about the policy (free-form, e.g. SR).
    """

    policy: Any
    num_timesteps: int
    source: str
    evaluation: dict[str, Any]

    @property
    def observation_space(self) -> Any:
        return self.policy.observation_space

    @property
    def action_space(self) -> Any:
        return self.policy.action_space

    def predict(self, obs: Any, deterministic: bool = True) -> tuple[np.ndarray, Any]:
        return self.policy.predict(obs, deterministic=deterministic)


def export_policy(
    model: Any,
    config_json: str,
    path: str | Path,
    *,
    source: str = "",
    evaluation: dict[str, Any] | None = None,
    half: bool = True,
) -> Path:
    """Write the actor of an SB3 SAC ``model`` with its training config to ``path`` (.pt).

    Args:
        model: The SB3 SAC model.
        config_json: The run's ``TrainConfig`` as JSON (``config.json``).
        path: Output file.
        source: Provenance text stored in the file.
        evaluation: Results to store beside the weights (shown by ``kvd demo``).
        half: Store float16 (halves the file; actions change by < 1e-3).
    """

    if len(model.observation_space.shape or ()) != 1:
        raise ValueError(
            "only policies on feature vectors (the pre-trained-CNN variants) can be exported; "
            f"this one observes {model.observation_space}"
        )
    actor = model.policy.actor.state_dict()
    # Weights in float16; normalization statistics and the fitted input projection stay
    # float32 (variances can be < 1e-5; the projection subtracts a mean of norm ~46). On the
    # CPU, so the file is the same whichever device trained the policy.
    weights = {
        k: (v.half() if half and v.is_floating_point() and not _keep_float32(k) else v).cpu()
        for k, v in actor.items()
    }
    obs_space, act_space = model.observation_space, model.action_space
    payload = {
        "format": FORMAT,
        "config": json.loads(config_json),
        "num_timesteps": int(model.num_timesteps),
        "observation_shape": list(obs_space.shape),
        "action_low": act_space.low.tolist(),
        "action_high": act_space.high.tolist(),
        "actor": weights,
        "source": source,
        "evaluation": evaluation or {},
    }
    return torch_save(payload, Path(path))  # temp name + rename: never a truncated .pt


def _keep_float32(key: str) -> bool:
    return "running_" in key or ".proj_" in key


def is_exported_policy(path: str | Path) -> bool:
    """Whether ``path`` names an exported policy file (by its ``.pt`` suffix)."""
    return Path(path).suffix == ".pt"


def load_exported(path: str | Path, device: str = "cpu") -> tuple[ExportedPolicy, str]:
    """``(policy, config JSON)`` of an exported policy file, the actor on ``device``
    (the file loads on any device, whichever it was exported from).

    Raises:
        FileNotFoundError: No such file.
        ValueError: Not a kvd policy file (or another format version).
    """
    import gymnasium as gym
    import torch
    from stable_baselines3.sac.policies import SACPolicy

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"policy file not found: {p}")
    check_zip(p, "kvd policy file")  # torch.load alone takes flipped bits as weights
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle / zip errors vary
        raise ValueError(f"{p} is not a kvd policy file: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{p} is not a {FORMAT} policy file (format: {found!r})")
    try:  # a damaged or hand-edited file: missing keys, wrong shapes, another config
        obs_space = gym.spaces.Box(
            -np.inf, np.inf, tuple(int(n) for n in payload["observation_shape"]), np.float32
        )
        act_space = gym.spaces.Box(
            np.asarray(payload["action_low"], np.float32),
            np.asarray(payload["action_high"], np.float32),
            dtype=np.float32,
        )
        config = from_dict(TrainConfig, payload["config"])  # any schema
        policy = SACPolicy(obs_space, act_space, lambda _: 0.0, **policy_kwargs(config))
        weights = {
            k: v.float() if v.is_floating_point() else v for k, v in payload["actor"].items()
        }
        policy.actor.load_state_dict(weights)
        policy.to(device)
        config_json = json.dumps(payload["config"])
        exported = ExportedPolicy(
            policy,
            int(payload["num_timesteps"]),
            str(payload["source"]),
            dict(payload["evaluation"]),
        )
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as exc:
        raise ValueError(f"{p} is a damaged {FORMAT} policy file: {exc!r}") from exc
    policy.set_training_mode(False)
    return exported, config_json


def config_json(config: Any) -> str:
    """A :class:`kvd.config.TrainConfig` as the JSON an exported policy stores."""
    return json.dumps(to_dict(config), indent=1)


def model_card(
    config: Any,
    path: str | Path,
    *,
    num_timesteps: int,
    source: str,
    evaluation: dict[str, Any],
    config_file: str | Path | None = None,
) -> str:
    """A markdown model card of an exported policy: what it is, its recipe (the config file that
    trains it), training targets and phantoms, domain randomization, where it came from, and
    the metrics stored with it. Written by ``kvd export-policy`` next to the ``.pt``; add the
    measured figures (``kvd eval``) by hand.

    Args:
        config: The run's :class:`kvd.config.TrainConfig`.
        path: The exported ``.pt``.
        num_timesteps: Steps the policy was trained for.
        source: Where it was exported from.
        evaluation: Results stored with it.
        config_file: The recipe's config file (``configs/models/NAME.yaml``); None: the
            resolved config saved beside the ``.pt``.
    """
    p = Path(path)
    env, run, sac = config.env, config.run, config.sac
    obs = env.observation
    target = env.task.target
    what_target = (
        "every target (LSA, LCA, BCA: drawn per training episode, `task.target: any`)"
        if target == "any"
        else f"the {target}"
    )
    seeds = env.phantoms.seeds
    if seeds is not None:
        lo, hi = seeds
        phantoms = (
            f"`Phantom.random` seeds {lo}-{hi - 1} ({hi - lo} anatomies, one drawn per episode"
            + (f"; pool `{env.phantoms.pool}`" if env.phantoms.pool else "")
            + f"). Evaluate on other seeds: `kvd eval --policy {p.name} --phantoms "
            f"random:A-B` refuses these."
        )
    else:
        phantoms = f"the fixed phantom `{env.phantoms.name}` only"
    rand = env.randomization.describe()
    recipe = config_file if config_file is not None else p.with_suffix(".yaml").name
    variant = obs.variant
    lines = [
        f"# {p.name}: navigation policy to {what_target} (SAC actor, `{variant}` variant)",
        "",
        f"- **What it is**: the actor of a SAC policy (stable-baselines3, {list(sac.net_arch)} "
        "ReLU, deterministic mean in test mode), input "
        + (
            f"the {len(entry_names(obs.state_features)) * obs.state_history}-entry knowledge "
            f"state vector (observables {', '.join(obs.state_features)}: `kvd.envs.observables`"
            + (f"; of the last {obs.state_history} steps" if obs.state_history > 1 else "")
            + ")"
            if not config.variant.image
            else f"the `{variant}` observation (encoder {obs.encoder})"
            + (
                f" and the knowledge state vector ({', '.join(obs.state_features)})"
                if config.variant.knowledge_state
                else ""
            )
        )
        + ", output (push/pull, rotation) in [-1, 1]^2.",
        f"- **Recipe**: `kvd train --config {recipe}`, then `kvd export-policy` of the run.",
        (
            f"- **Trained** on {num_timesteps} labelled states on {phantoms}"
            if config.algorithm == "dagger"
            else f"- **Trained** for {num_timesteps} steps on {phantoms}"
        ),
        f"- **Tip source in training**: {env.knowledge.tip_source}"
        + (
            f", oracle noise {env.knowledge.tip_noise_px:g} full-res px"
            if env.knowledge.tip_noise_px
            else ""
        )
        + (", binned sensor noise" if env.camera.binned_noise else ""),
        "- **Domain randomization**: " + ("off" if not rand else "; ".join(rand)),
        "- **Success**: "
        + (
            "the tip within delta of the target's cross-section of the lumen "
            "(`task.success_region: section`, not the paper's); it ends its episodes there, so "
            "evaluate it with `--success-region point` to measure the paper's target point too"
            if env.task.success_region == "section"
            else "the tip within delta of the target point (the paper's)"
        ),
        "- **Learned by**: "
        + (
            f"DAgger from the privileged lookahead planner (`kvd.experts.lookahead`): "
            f"{config.dagger.rounds} rounds of {config.dagger.episodes} episodes, the planner's "
            f"action executed with probability {config.dagger.beta:g} x "
            f"{config.dagger.beta_decay:g}^(round - 1) after round 0 (`kvd.agents.dagger`); "
            "only the actor is trained"
            if config.algorithm == "dagger"
            else "SAC from the reward"
        ),
        "- **Demonstrations**: "
        + (
            f"{run.demo_episodes} episodes of the ground-truth scripted controller, run "
            "through the training env, in the replay buffer before learning started "
            "(`run.demo_episodes`, `kvd.agents.demos`)"
            if run.demo_episodes
            else "the planner's labels of every state its rollouts visited (`dagger/round_K.npz`)"
            if config.algorithm == "dagger"
            else "none (SAC from its own experience only)"
        ),
        "- **Initial weights**: "
        + (
            f"`{run.init_from}` (`run.init_from`: fine-tuned from it; the steps above are "
            "the fine-tuning's"
            + (
                "; its training's Phantom.random seeds "
                + ", ".join(f"{lo}-{hi - 1}" for lo, hi in run.init_phantom_seeds)
                + " are refused by `kvd eval --phantoms` too)"
                if run.init_phantom_seeds
                else ")"
            )
            if run.init_from
            else "fresh (trained from scratch)"
        ),
        f"- **Exported from**: `{source}`",
    ]
    selection = evaluation.get("selection")
    if selection:
        lines.append(f"- **Checkpoint choice**: {json.dumps(selection)}")
    metrics = evaluation.get("metrics")
    if metrics:
        sr = metrics.get("sr_pct", {}).get("mean")
        meta = evaluation.get("meta", {})
        lines.append(
            f"- **Test** ({meta.get('target', '?')}, {meta.get('tip', '?')} tip, seeds "
            f"{meta.get('seeds', '?')}): SR {sr:.0f}%"
            if sr is not None
            else "- **Test**: see metrics"
        )
    lines += [
        "- **Figures to add**: `kvd eval --policy FILE` (its training phantom, 20 episodes per "
        "target) and `python -m benchmarks.generalization --policy FILE --first-seed S "
        "--phantoms 100` on unseen anatomies (seeds below 10000, outside the training range).",
        "",
    ]
    return "\n".join(lines)
