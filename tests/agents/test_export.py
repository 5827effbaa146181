"""Exported policies: the actor in a small file acts like the SB3 model it came from."""

import json

import numpy as np
import pytest

from kvd.agents.export import config_json, export_policy, load_exported
from kvd.agents.loading import load_policy
from kvd.config import TrainConfig, from_dict
from tests.helpers import legacy_config_json, train_tiny_policy


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    return train_tiny_policy(tmp_path_factory.mktemp("run"), variant="kvd+state")


@pytest.mark.parametrize("half", [True, False])
def test_exported_actor_gives_the_models_actions(tiny_run, tmp_path, half):
    loaded = load_policy(tiny_run)
    out = export_policy(
        loaded.model,
        config_json(loaded.config),
        tmp_path / "nav.pt",
        evaluation={"sr": 1},
        half=half,
    )
    exported, cfg_text = load_exported(out)
    assert from_dict(TrainConfig, json.loads(cfg_text)) == loaded.config
    assert exported.num_timesteps == loaded.model.num_timesteps
    assert exported.evaluation == {"sr": 1}
    obs = np.random.default_rng(0).normal(size=(6, *exported.observation_space.shape))
    want = np.stack([loaded.model.predict(o, deterministic=True)[0] for o in obs])
    got = np.stack([exported.predict(o.astype(np.float32))[0] for o in obs])
    np.testing.assert_allclose(got, want, atol=2e-3 if half else 1e-6)
    again = load_policy(out)  # what kvd run / eval / demo call
    assert again.config.variant.name == "kvd+state" and again.model_path == out


def test_a_file_exported_before_schema_2_loads(tiny_run, tmp_path):
    loaded = load_policy(tiny_run)
    flat = json.dumps(legacy_config_json(loaded.config))  # what older kvd stored
    out = export_policy(loaded.model, flat, tmp_path / "old.pt")
    assert load_policy(out).config == loaded.config


def test_bad_policy_files_say_what_is_wrong(tmp_path):
    import torch

    with pytest.raises(FileNotFoundError, match="not found"):
        load_exported(tmp_path / "none.pt")
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="kvd-policy-v1"):
        load_exported(tmp_path / "other.pt")
