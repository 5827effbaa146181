"""Reading configs of older layouts: schema 1 (the flat ``config.json`` of earlier runs) to 2.

Schema 1 was a flat ``TrainConfig`` (``target``, ``variant``, ``total_steps``, ``batch_size`` ...)
with ``env``, a dict of overrides of the flat ``NavEnvConfig`` of the time. :data:`LEGACY_ENV_KEYS`
says where each of its fields lives now; :func:`upgrade` rewrites a whole file.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

from kvd.config.env import BASE_STATE_FEATURES, EnvConfig
from kvd.config.randomization import RandomizationConfig
from kvd.config.train import SCHEMA_VERSION
from kvd.config.variants import VARIANTS

#: Flat ``NavEnvConfig`` field of schema 1 -> (section, field) of :class:`kvd.config.EnvConfig`.
LEGACY_ENV_KEYS: dict[str, tuple[str, str]] = {
    "target": ("task", "target"),
    "target_px": ("task", "target_px"),
    "target_weights": ("task", "target_weights"),
    "success_distance_px": ("task", "success_distance_px"),
    "success_region": ("task", "success_region"),
    "success_reward": ("task", "success_reward"),
    "boundary_penalty": ("task", "boundary_penalty"),
    "w1": ("task", "w1"),
    "w2": ("task", "w2"),
    "euclidean_weight": ("task", "euclidean_weight"),
    "remaining": ("task", "remaining"),
    "slack_margin_mm": ("task", "slack_margin_mm"),
    "max_episode_steps": ("task", "max_episode_steps"),
    "max_translation_mm": ("task", "max_translation_mm"),
    "max_rotation_deg": ("task", "max_rotation_deg"),
    "forward_range_mm": ("task", "forward_range_mm"),
    "backward_range_mm": ("task", "backward_range_mm"),
    "initial_rotation_deg": ("task", "initial_rotation_deg"),
    "tip_source": ("knowledge", "tip_source"),
    "tip_noise_px": ("knowledge", "tip_noise_px"),
    "detector_weights": ("knowledge", "detector_weights"),
    "segmenter_weights": ("knowledge", "segmenter_weights"),
    "planner": ("knowledge", "planner"),
    "phantom": ("phantoms", "name"),
    "phantom_seeds": ("phantoms", "seeds"),
    "phantom_pool": ("phantoms", "pool"),
    "phantom_repeat": ("phantoms", "repeat"),
    "platform_cache_size": ("phantoms", "cache_size"),
    "render_width_px": ("camera", "render_width_px"),
    "render_height_px": ("camera", "render_height_px"),
    "reference_width_px": ("camera", "reference_width_px"),
    "binned_noise": ("camera", "binned_noise"),
    "obs_width_px": ("observation", "width_px"),
    "obs_height_px": ("observation", "height_px"),
    "state_lookahead_mm": ("observation", "lookahead_mm"),
    "mark_tip": ("observation", "mark_tip"),
    "marks": ("observation", "marks"),
}
#: Schema-1 flags that appended observables to the state vector, in the vector's order.
LEGACY_STATE_FLAGS: dict[str, str] = {
    "state_heading": "tip_heading",
    "state_slack": "slack",
    "state_near_target": "near_target",
    "state_path_ahead": "path_ahead",
}
#: Schema-1 env fields the variant decided (they had to agree with it).
_VARIANT_ENV_KEYS = ("observation", "reward", "knowledge_state")
#: Schema-1 ``TrainConfig`` field -> (section, field) of schema 2 (``env`` handled apart).
LEGACY_TRAIN_KEYS: dict[str, tuple[str, ...]] = {
    "target": ("env", "task", "target"),
    "variant": ("env", "observation", "variant"),
    "encoder": ("env", "observation", "encoder"),
    "encoder_weights": ("env", "observation", "encoder_weights"),
    "total_steps": ("run", "steps"),
    "seed": ("run", "seed"),
    "checkpoint_every": ("run", "checkpoint_every"),
    "eval_every": ("run", "eval_every"),
    "eval_episodes": ("run", "eval_episodes"),
    "n_envs": ("run", "n_envs"),
    "demo_episodes": ("run", "demo_episodes"),
    "init_from": ("run", "init_from"),
    "init_phantom_seeds": ("run", "init_phantom_seeds"),
    "progress": ("run", "progress"),
    "batch_size": ("sac", "batch_size"),
    "buffer_size": ("sac", "buffer_size"),
    "learning_starts": ("sac", "learning_starts"),
    "train_freq": ("sac", "train_freq"),
    "gradient_steps": ("sac", "gradient_steps"),
    "learning_rate": ("sac", "learning_rate"),
    "net_arch": ("sac", "net_arch"),
    "gamma": ("sac", "gamma"),
    "timeout_terminal": ("sac", "timeout_terminal"),
    "normalize_features": ("sac", "normalize_features"),
    "feature_projection": ("sac", "feature_projection"),
}
# Schema-1 defaults of fields added over its life: a file without them predates the option.
_LEGACY_MISSING = {"normalize_features": False, "feature_projection": 0, "demo_episodes": 0}


def schema_of(data: dict[str, Any]) -> int:
    """The schema version of a config dict: its ``schema_version``; without one, the current
    schema when it holds only the sections ``env`` / ``sac`` / ``run`` (an env of sections),
    else 1 (the flat layout of runs before schema 2)."""
    if "schema_version" in data:
        return int(data["schema_version"])
    sections = {f.name for f in dataclasses.fields(EnvConfig)}
    env = data.get("env") or {}
    if (
        set(data) <= {"algorithm", "env", "sac", "run", "dagger"}
        and isinstance(env, dict)
        and set(env) <= sections
    ):
        return SCHEMA_VERSION
    return 1


def legacy_env(flat: dict[str, Any], variant: str) -> dict[str, Any]:
    """A schema-1 flat env dict as the sections of :class:`kvd.config.EnvConfig` (a dict).

    Args:
        flat: ``NavEnvConfig`` fields of schema 1 (or ``gym.make`` keywords of that form).
        variant: The run's variant, which the observation and reward fields must agree with.

    Raises:
        ValueError: An unknown field, or an observation / reward the variant does not give.
    """
    out: dict[str, dict[str, Any]] = {}
    spec = VARIANTS[variant]
    derived = {
        "observation": spec.observation,
        "reward": spec.reward,
        "knowledge_state": spec.knowledge_state,
    }
    extra: list[str] = []
    for key, value in flat.items():
        if key in _VARIANT_ENV_KEYS:
            if value != derived[key]:
                raise ValueError(
                    f"schema-1 env {key}={value!r} differs from the {variant!r} variant's "
                    f"{derived[key]!r}: no variant gives that combination"
                )
        elif key in LEGACY_STATE_FLAGS:
            if value:
                extra.append(key)
        elif key == "randomization":
            out["randomization"] = {} if value is None else copy.deepcopy(value)
        elif key in LEGACY_ENV_KEYS:
            section, name = LEGACY_ENV_KEYS[key]
            out.setdefault(section, {})[name] = copy.deepcopy(value)
        else:
            raise ValueError(f"schema-1 env field {key!r} is not known")
    # Schema 1 ended every episode at the point unless told otherwise.
    out.setdefault("task", {}).setdefault("success_region", "point")
    if extra:
        order = list(LEGACY_STATE_FLAGS)
        names = [LEGACY_STATE_FLAGS[k] for k in sorted(extra, key=order.index)]
        out.setdefault("observation", {})["state_features"] = [*BASE_STATE_FEATURES, *names]
    out.setdefault("observation", {})["variant"] = variant
    if out.get("phantoms", {}).get("name") is None:
        out.get("phantoms", {}).pop("name", None)
    return out


def upgrade(data: dict[str, Any]) -> dict[str, Any]:
    """A config dict of any schema as one of the current schema (a new dict).

    Raises:
        ValueError: A field no schema knows, or a newer schema than this kvd reads.
    """
    version = schema_of(data)
    if version == SCHEMA_VERSION:
        return {"schema_version": SCHEMA_VERSION, **copy.deepcopy(data)}
    if version > SCHEMA_VERSION:
        raise ValueError(
            f"config schema {version} is newer than this kvd reads ({SCHEMA_VERSION}): upgrade kvd"
        )
    return _v1_to_v2(data)


def _v1_to_v2(old: dict[str, Any]) -> dict[str, Any]:
    d = {**_LEGACY_MISSING, **copy.deepcopy(old)}
    variant = d.get("variant", "kvd")
    new: dict[str, Any] = {"schema_version": 2, "env": {}, "sac": {}, "run": {}}
    env = legacy_env(dict(d.pop("env", {}) or {}), variant)
    new["env"] = env
    width = d.pop("obs_size_px", None)
    if width is not None:  # the env's own sizes win, as they did in schema 1
        obs = env.setdefault("observation", {})
        obs.setdefault("width_px", width)
        obs.setdefault("height_px", width)
    for key, value in d.items():
        if key not in LEGACY_TRAIN_KEYS:
            raise ValueError(f"schema-1 config field {key!r} is not known")
        *path, name = LEGACY_TRAIN_KEYS[key]
        node = new
        for part in path:
            node = node.setdefault(part, {})
        if key == "target" and "target" in node:
            continue  # the env's own target overrides the run's, as schema 1 did
        node[name] = value
    return new


def flat_overrides(fields: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Env settings given by field name (``target="BCA"``, ``tip_source="detector"``: the
    flat names of schema 1, :data:`LEGACY_ENV_KEYS`) or as whole sections
    (``task={"target": "BCA"}``) as section dicts for :meth:`kvd.config.EnvConfig.replace`.

    Raises:
        ValueError: A name that is neither.
    """
    sections = {f.name for f in dataclasses.fields(EnvConfig)}
    out: dict[str, dict[str, Any]] = {}
    for key, value in fields.items():
        if key in sections:
            if key == "randomization" and value is None:
                out[key] = RandomizationConfig()  # type: ignore[assignment]
                continue
            if not isinstance(value, dict):
                out[key] = value
                continue
            out.setdefault(key, {}).update(value)
        elif key in LEGACY_ENV_KEYS:
            section, name = LEGACY_ENV_KEYS[key]
            out.setdefault(section, {})[name] = value
        else:
            raise ValueError(
                f"unknown env setting {key!r}: give a section ({', '.join(sorted(sections))}) "
                f"or one of {sorted(LEGACY_ENV_KEYS)}"
            )
    return out


def legacy_env_config(**flat: Any) -> Any:
    """An :class:`kvd.config.EnvConfig` from the flat ``NavEnvConfig`` keywords of schema 1
    (``target="LCA", knowledge_state=True, state_heading=True``), for scripts written against
    it. The variant follows from ``observation``, ``reward`` and ``knowledge_state`` (the
    image variants; ``variant=`` names one outright).

    Raises:
        ValueError: An unknown field, or a combination no variant gives.
    """
    variant = flat.pop("variant", None)
    if variant is None:
        key = (
            flat.get("observation", "explicit"),
            flat.get("reward", "pnr"),
            bool(flat.get("knowledge_state", False)),
        )
        by_key = {
            (v.observation, v.reward, v.knowledge_state): name
            for name, v in VARIANTS.items()
            if v.image and v.pretrained_cnn
        }
        if key not in by_key:
            raise ValueError(f"no variant observes {key[0]} frames with the {key[1]} reward")
        variant = by_key[key]
    return EnvConfig(**legacy_env(flat, variant))
