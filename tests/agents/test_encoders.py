"""Frozen encoders and the encoder observation wrapper."""

import numpy as np
import pytest
import torch

from kvd.agents.encoders import ENCODERS, EncoderWrapper, FrozenEncoder
from kvd.config import EnvConfig, ObservationConfig
from kvd.envs import GuidewireNavEnv
from kvd.envs.testing import FakePlatform


def nav_env(variant: str = "kvd") -> GuidewireNavEnv:
    """The nav env of ``variant`` with 48 px observations on the fake platform."""
    obs = ObservationConfig(variant=variant, width_px=48, height_px=48)
    return GuidewireNavEnv(EnvConfig(observation=obs), platform=FakePlatform())


def test_wrapper_output_shape_and_frozen_weights():
    env = EncoderWrapper(nav_env(), "test-cnn")
    assert env.observation_space.shape == (16,)
    before = [p.clone() for p in env.encoder.parameters()]
    obs, _ = env.reset(seed=0)
    assert obs.shape == (16,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    env.encoder.train()  # must stay in eval mode: BatchNorm statistics frozen
    assert not env.encoder.training and not any(m.training for m in env.encoder.modules())
    for _ in range(3):
        obs2, *_ = env.step(env.action_space.sample())
    assert all(not p.requires_grad for p in env.encoder.parameters())
    assert all(torch.equal(a, b) for a, b in zip(before, env.encoder.parameters(), strict=True))
    bn = next(m for m in env.encoder.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert bn.num_batches_tracked.item() == 0
    assert obs2.shape == (16,)


def test_efficientnet_lite0_features_and_normalization():
    enc = FrozenEncoder("efficientnet-lite0")
    assert enc.feature_dim == 1280
    assert enc.mean.flatten().tolist() == [127.0] * 3 and enc.std.flatten().tolist() == [128.0] * 3
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    f1, f2 = enc.encode(img), enc.encode(np.zeros_like(img))
    assert f1.shape == (1280,) and np.isfinite(f1).all() and not np.allclose(f1, f2)
    # encode() runs a traced copy per input shape: the same features as the eager module.
    with torch.inference_mode():
        eager = enc(torch.from_numpy(img)[None])[0].numpy()
    np.testing.assert_allclose(f1, eager, atol=1e-4)
    assert (64, 64) in {k[1:3] for k in enc._traced}


def test_missing_weights_name_the_file(tmp_path, monkeypatch):
    monkeypatch.setenv("KVD_WEIGHTS", str(tmp_path))
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    for name in ("resnet18", "resnet50"):
        with pytest.raises(FileNotFoundError, match=ENCODERS[name].weights_file):
            FrozenEncoder(name)
    with pytest.raises(ValueError, match="unknown encoder"):
        FrozenEncoder("random-cnn")


@pytest.mark.slow  # ~10 s: builds two resnet18s
def test_resnet18_loads_a_local_weights_file(tmp_path):
    import torchvision

    path = tmp_path / ENCODERS["resnet18"].weights_file
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), path)
    enc = FrozenEncoder("resnet18", weights=path)
    assert enc.encode(np.zeros((64, 64, 3), np.uint8)).shape == (512,)


def test_wrapper_appends_the_knowledge_state_to_the_features():
    from kvd.config import BASE_STATE_FEATURES
    from kvd.envs.observables import entry_names

    base = nav_env("kvd+state")
    env = EncoderWrapper(base, "test-cnn")
    n = len(entry_names(BASE_STATE_FEATURES))
    assert env.observation_space.shape == (16 + n,)
    obs, _ = env.reset(seed=0)
    raw, _ = base.reset(seed=0)
    np.testing.assert_array_equal(obs[16:], raw["state"])
    np.testing.assert_allclose(obs[:16], env.encoder.encode(raw["image"]), rtol=1e-6)
