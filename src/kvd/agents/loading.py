"""Loading a trained policy (a run folder, an SB3 ``.zip``, an exported ``.pt``) and the env it
runs in."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kvd.agents.envs import policy_env
from kvd.agents.export import is_exported_policy, load_exported
from kvd.agents.run_folder import RunFolder
from kvd.agents.safe_load import UntrustedFileError, load_sac
from kvd.atomic import check_zip
from kvd.config import ConfigError, TrainConfig, from_dict
from kvd.config.migrate import flat_overrides
from kvd.config.randomization import RandomizationConfig
from kvd.platform import Platform


@dataclass
class LoadedPolicy:
    """A trained SAC policy with the training configuration that says how to observe.

    Attributes:
        model: The stable-baselines3 SAC model (on the device it was loaded to), or the
            :class:`kvd.agents.export.ExportedPolicy` of an exported ``.pt`` file.
        config: The run's :class:`kvd.config.TrainConfig` (variant, encoder, observation).
        model_path: The file loaded.
        run_dir: The run folder (the ``.pt``'s folder for an exported policy).
    """

    model: Any
    config: TrainConfig
    model_path: Path
    run_dir: Path

    def predict(self, obs: Any, deterministic: bool = True) -> tuple[np.ndarray, Any]:
        return self.model.predict(obs, deterministic=deterministic)


def resolve_policy_files(path: str | Path) -> tuple[Path, RunFolder]:
    """``(model zip, run folder)`` of a run folder written by ``kvd train`` or of a model zip.

    A run folder gives ``final_model.zip``, else its newest intact checkpoint, else
    ``eval/best_model.zip``. A zip needs its run's config next to it or one folder up
    (``checkpoints/`` and ``eval/`` of a run folder).

    Raises:
        FileNotFoundError: Nothing there, or no model / no config (says what is missing).
        ValueError: A file that is not a ``.zip``.
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"policy not found: {p} (give a `kvd train` run folder or a .zip)")
    if p.is_dir():
        folder = RunFolder(p)
        folder.config_path()  # says what is missing
        return folder.model(), folder
    if p.suffix != ".zip":
        raise ValueError(f"policy file {p} is not an SB3 .zip (or give the run folder)")
    return p, RunFolder.of_model(p)


def load_policy(
    path: str | Path, device: str = "cpu", *, trust_pickle: bool = False
) -> LoadedPolicy:
    """Load a trained policy onto ``device``: a run folder, an SB3 ``.zip`` with its run's
    config, or an exported policy file (``.pt``, :mod:`kvd.agents.export`). Files saved on a
    GPU load on the CPU and the other way round; configs of older layouts are upgraded.
    Nothing in the file runs: a zip's pickled attributes are read by a restricted unpickler
    (:mod:`kvd.agents.safe_load`) unless ``trust_pickle``; an exported ``.pt`` is read with
    ``weights_only=True``.

    Raises:
        FileNotFoundError: See :func:`resolve_policy_files`.
        UntrustedFileError: The zip's pickled attributes refer to something no kvd policy
            holds (it would run code).
        ValueError: The config is not a valid training config, or the zip is no SAC model.
    """
    if is_exported_policy(path):
        exported, cfg_text = load_exported(path, device)
        p = Path(path)
        return LoadedPolicy(exported, config_from_json(cfg_text, p), p, p.parent)
    model_path, folder = resolve_policy_files(path)
    config = folder.read_config()

    try:
        check_zip(model_path, "SB3 model")  # SB3 would load flipped bits as weights
        model = load_sac(model_path, device=device, trust_pickle=trust_pickle)
    except UntrustedFileError:
        raise
    except Exception as exc:  # SB3 raises a zoo of errors for a foreign or broken zip
        reason = str(exc).replace(f"{model_path} is ", "")  # the path said once, in front
        raise ValueError(f"{model_path} is not a loadable SB3 SAC model: {reason}") from exc
    return LoadedPolicy(model=model, config=config, model_path=model_path, run_dir=folder.root)


def config_from_json(text: str, where: str | Path = "the policy file") -> TrainConfig:
    """The :class:`TrainConfig` stored in an exported policy (JSON of any schema).

    Raises:
        ValueError: Not a valid training config.
    """
    import json

    try:
        return from_dict(TrainConfig, json.loads(text))
    except (ConfigError, ValueError) as exc:
        raise ValueError(f"{where}: its training config is not valid: {exc}") from None


def make_run_env(
    policy: LoadedPolicy,
    platform: Platform,
    *,
    device: str = "cpu",
    nav_wrapper: Callable[[Any], Any] | None = None,
    **overrides: Any,
) -> Any:
    """The env a trained policy runs in: the training pipeline (nav env, the variant's
    observation model, the same frozen encoder) over ``platform``, with test-time overrides.

    Args:
        policy: The loaded policy (its config decides observation and encoder).
        platform: Sim or bench platform (wrap it in a :class:`kvd.evaluation.rollout.PlatformTap`
            to record frames).
        device: Torch device of the frozen encoder, FR-UNet and YOLOv8.
        nav_wrapper: Wraps the nav env below the encoder.
        **overrides: Env settings for the run, as sections (``task={"target": "BCA"}``) or by
            field name (``target="BCA"``, ``tip_source="detector"``, ``segmenter_weights=...``,
            ``max_episode_steps=...``: :func:`kvd.config.migrate.flat_overrides`). The training
            phantoms and the domain randomization are cleared (test mode: the given platform).

    Raises:
        ValueError: The env's observation space differs from the one the policy was trained on.
    """
    cfg = policy.config.env
    test = cfg.replace(
        phantoms=dataclasses.replace(cfg.phantoms, seeds=None, pool=None),
        randomization=RandomizationConfig(),
    ).replace(**flat_overrides(overrides))
    env = policy_env(test, platform=platform, device=device, nav_wrapper=nav_wrapper)
    want, got = policy.model.observation_space, env.observation_space
    # SB3 stores image spaces channels-first (VecTransposeImage) and transposes in predict.
    got_shape, want_shape = tuple(got.shape or ()), tuple(want.shape or ())
    hwc_as_chw = len(got_shape) == 3 and want_shape == (got_shape[2], *got_shape[:2])
    if (want_shape != got_shape and not hwc_as_chw) or want.dtype != got.dtype:
        env.close()
        raise ValueError(
            f"the env's observation {got} does not match the policy's {want}: "
            f"(variant {test.observation.variant}, encoder {test.observation.encoder})"
        )
    return env
