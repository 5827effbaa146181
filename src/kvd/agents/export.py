"""Export a trained SAC policy as a small file (the actor only), and load it back.

A ``kvd train`` run leaves SB3 zips with both critics, their targets and the Adam states:
~5x the actor, and float32. Test mode needs only the actor's deterministic action, so the
exported file holds the actor's weights (float16 by default: ~0.8 MB for the 1295-d
``kvd+state`` input), the run's ``config.json`` and where it came from. That is what kvd
ships for ``kvd demo`` and what ``kvd run --policy FILE.pt`` accepts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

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
    import torch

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
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, out)
    return out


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
    try:
        payload = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle / zip errors vary
        raise ValueError(f"{p} is not a kvd policy file: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{p} is not a {FORMAT} policy file (format: {found!r})")
    obs_space = gym.spaces.Box(-np.inf, np.inf, tuple(payload["observation_shape"]), np.float32)
    act_space = gym.spaces.Box(
        np.asarray(payload["action_low"], np.float32),
        np.asarray(payload["action_high"], np.float32),
        dtype=np.float32,
    )
    from kvd.agents.sac import TrainConfig, policy_kwargs

    config = TrainConfig.from_json(json.dumps(payload["config"]))
    policy = SACPolicy(obs_space, act_space, lambda _: 0.0, **policy_kwargs(config))
    weights = {k: v.float() if v.is_floating_point() else v for k, v in payload["actor"].items()}
    policy.actor.load_state_dict(weights)
    policy.to(device)
    policy.set_training_mode(False)
    exported = ExportedPolicy(
        policy, int(payload["num_timesteps"]), str(payload["source"]), dict(payload["evaluation"])
    )
    return exported, json.dumps(payload["config"])
