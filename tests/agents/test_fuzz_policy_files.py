"""Fuzzing policy and checkpoint files: truncated, bit-flipped, of another format or of another
variant. Each loads, or ends in FileNotFoundError / ValueError naming the file, before any
platform is touched."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kvd.agents.export import config_json, export_policy
from kvd.agents.loading import load_policy, make_run_env
from kvd.agents.run_folder import CONFIG_FILE, LEGACY_CONFIG_FILE, RunFolder
from kvd.envs.testing import FakePlatform
from tests.helpers import fuzz_examples, train_tiny_policy


class CountingPlatform(FakePlatform):
    moves = 0

    def move(self, translation_mm, rotation_deg):
        self.moves += 1
        return super().move(translation_mm, rotation_deg)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("policies")
    kvd_run = train_tiny_policy(root / "kvd", variant="kvd")
    state_run = train_tiny_policy(root / "state", variant="state")
    loaded = load_policy(kvd_run)
    pt = export_policy(loaded.model, config_json(loaded.config), root / "nav.pt")
    obs = np.random.default_rng(0).normal(size=(4, *loaded.model.observation_space.shape))
    return {
        "obs": obs.astype(np.float32),
        "pt_actions": _actions(load_policy(pt), obs),
        "zip_actions": _actions(loaded, obs),
        "pt": pt.read_bytes(),
        "zip": (kvd_run / "final_model.zip").read_bytes(),
        "config": RunFolder(kvd_run).config_file.read_text(),
        "state_zip": (state_run / "final_model.zip").read_bytes(),
    }


def _actions(policy, obs):
    return np.stack([policy.model.predict(o, deterministic=True)[0] for o in obs])


def _load(path):
    try:
        return load_policy(path)
    except (FileNotFoundError, ValueError) as exc:
        assert path.name in str(exc) or str(path.parent) in str(exc), exc
        return exc


@st.composite
def damaged(draw, data: bytes):
    how = draw(st.sampled_from(["truncate", "flip", "splice", "random"]))
    if how == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    if how == "random":
        return draw(st.binary(max_size=2000))
    b = bytearray(data)
    i = draw(st.integers(0, len(b) - 1))
    if how == "flip":
        b[i] ^= 1 << draw(st.integers(0, 7))
        return bytes(b)
    return bytes(b[:i]) + draw(st.binary(min_size=1, max_size=64)) + bytes(b[i:])


@settings(max_examples=fuzz_examples(0.3))
@given(data=st.data())
def test_fuzz_damaged_exported_policy_files(files, tmp_path_factory, data):
    path = tmp_path_factory.mktemp("pt") / "nav_LSA.pt"
    path.write_bytes(data.draw(damaged(files["pt"])))
    out = _load(path)
    if not isinstance(out, Exception):  # a flip in zip padding: the weights are intact
        np.testing.assert_array_equal(_actions(out, files["obs"]), files["pt_actions"])


@settings(max_examples=fuzz_examples(0.2))
@given(data=st.data())
def test_fuzz_damaged_checkpoint_zips(files, tmp_path_factory, data):
    folder = tmp_path_factory.mktemp("zip")
    (folder / CONFIG_FILE).write_text(files["config"])
    path = folder / "sac_100_steps.zip"
    path.write_bytes(data.draw(damaged(files["zip"])))
    out = _load(path)
    if not isinstance(out, Exception):
        np.testing.assert_array_equal(_actions(out, files["obs"]), files["zip_actions"])


@settings(max_examples=fuzz_examples(0.2))
@given(
    text=st.text(max_size=300)
    | st.sampled_from(["{}", "[]", '{"net_arch": [8]}', "null", "env: 5", "sac: [1]"]),
    name=st.sampled_from([CONFIG_FILE, LEGACY_CONFIG_FILE]),
)
def test_fuzz_damaged_run_configs(files, tmp_path_factory, text, name):
    folder = tmp_path_factory.mktemp("cfg")
    (folder / name).write_text(text)
    (folder / "final_model.zip").write_bytes(files["zip"])
    out = _load(folder)
    assert isinstance(out, ValueError) or out.config is not None


def test_wrong_format_files_are_refused(files, tmp_path):
    import torch

    (tmp_path / CONFIG_FILE).write_text(files["config"])
    torch.save({"weights": [1, 2]}, tmp_path / "weights.pt")
    assert "kvd-policy-v1" in str(_load(tmp_path / "weights.pt"))
    (tmp_path / "policy.pt").write_text(json.dumps({"format": "kvd-policy-v1"}))
    assert isinstance(_load(tmp_path / "policy.pt"), ValueError)
    torch.save({"format": "kvd-policy-v1", "config": {}}, tmp_path / "half.pt")
    assert "damaged" in str(_load(tmp_path / "half.pt"))
    with zipfile.ZipFile(tmp_path / "model.zip", "w") as z:
        z.writestr("data", "not json")
    assert "not a loadable SB3 SAC model" in str(_load(tmp_path / "model.zip"))
    assert isinstance(_load(tmp_path / "nothing.zip"), FileNotFoundError)


def test_another_variants_checkpoint_is_refused_before_anything_moves(files, tmp_path):
    # A `state` policy's zip next to a `kvd` run's config (a copy gone wrong).
    (tmp_path / CONFIG_FILE).write_text(files["config"])
    (tmp_path / "final_model.zip").write_bytes(files["state_zip"])
    policy = load_policy(tmp_path)
    platform = CountingPlatform()
    with pytest.raises(ValueError, match="does not match the policy"):
        make_run_env(policy, platform)
    assert platform.moves == 0
