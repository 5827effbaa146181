"""--device: parsing and resolution, the one-line error for CUDA without a GPU, the CPU path,
and policies saved on a GPU loading on the CPU (map_location).

This machine has no GPU: a GPU is simulated where only the bookkeeping is tested, and files
"saved on a GPU" are made by tagging their storages as CUDA ones (what torch.save records)."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
import torch

from kvd.cli.main import main
from kvd.device import DeviceError, check_device_spec, resolve_device


@pytest.fixture
def no_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture
def one_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)


def test_device_specs_resolve(no_gpu):
    assert resolve_device("cpu") == "cpu" and resolve_device("auto") == "cpu"
    assert check_device_spec(" CUDA:1 ") == "cuda:1"
    for bad in ("gpu", "cuda:", "cuda:-1", "mps", ""):
        with pytest.raises(DeviceError, match="must be auto, cpu, cuda or cuda:N"):
            resolve_device(bad)
    with pytest.raises(DeviceError) as exc:
        resolve_device("cuda")
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith("device 'cuda': ") and "use --device cpu" in msg


def test_device_specs_with_a_gpu(one_gpu):
    assert resolve_device("auto") == resolve_device("cuda") == resolve_device("cuda:0") == "cuda:0"
    with pytest.raises(DeviceError, match=r"torch sees 1 GPU \(cuda:0..cuda:0\)"):
        resolve_device("cuda:1")


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--out", "{tmp}/run"],
        ["eval", "--policy", "{tmp}/none"],
        ["run", "--policy", "{tmp}/none"],
        ["demo", "--out", "{tmp}/demo"],
        ["reproduce", "--out", "{tmp}/repro", "--estimate-only"],
        ["perception", "train-seg", "--out", "{tmp}/seg"],
        ["perception", "eval-seg"],
        ["perception", "train-tip", "--out", "{tmp}/tip"],
        ["perception", "eval-tip"],
    ],
)
def test_cuda_without_a_gpu_is_one_line_for_every_command(argv, tmp_path, capsys, no_gpu):
    args = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main([*args, "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    command = " ".join(a for a in argv[:2] if not a.startswith("-"))
    assert err.startswith(f"kvd {command}: --device 'cuda': "), err
    assert "\n" not in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


def test_reproduce_ray_gpus_with_device_cpu_is_refused(tmp_path, capsys):
    argv = ["reproduce", "--backend", "ray", "--gpus-per-run", "1", "--device", "cpu"]
    assert main([*argv, "--out", str(tmp_path / "r"), "--estimate-only"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--gpus-per-run > 0 with --device 'cpu'" in err and "\n" not in err


def test_the_commands_hand_device_cpu_to_the_library(tmp_path, monkeypatch):
    import kvd.agents.train as agents_train
    import kvd.evaluation.policy_eval as policy_eval
    import kvd.evaluation.reproduce.driver as driver

    seen: dict = {}

    class Stop(Exception):
        pass

    def grab(name):
        def f(*args, **kwargs):
            seen[name] = kwargs.get("device", getattr(args[0], "device", None))
            raise Stop

        return f

    monkeypatch.setattr(agents_train, "train", grab("train"))
    monkeypatch.setattr(policy_eval, "evaluate_policy", grab("eval"))
    monkeypatch.setattr(driver, "reproduce", grab("reproduce"))
    for argv in (
        ["train", "--variant", "state", "--out", str(tmp_path / "t")],
        ["eval", "--policy", str(tmp_path)],
    ):
        with pytest.raises(Stop):
            main([*argv, "--device", "cpu"])
    with pytest.raises(Stop):
        main(["reproduce", "--out", str(tmp_path / "r"), "--device", "auto"])
    assert seen == {"train": "cpu", "eval": "cpu", "reproduce": "auto"}  # auto: per worker


@contextlib.contextmanager
def _saved_as_cuda(monkeypatch):
    """torch.save records CUDA storage locations, as on a GPU machine."""
    import torch.serialization as ser

    with monkeypatch.context() as m:
        m.setattr(ser, "location_tag", lambda storage: "cuda:0")
        yield


def test_policies_saved_on_a_gpu_load_on_the_cpu(two_seed_local, tmp_path, monkeypatch, no_gpu):
    from kvd.agents.export import config_json, export_policy
    from kvd.agents.loading import load_policy
    from kvd.agents.run_folder import RunFolder

    run = two_seed_local[0] / "LSA" / "kvd" / "seed_0"  # a tiny trained kvd run
    loaded = load_policy(run, device="cpu")
    assert {p.device.type for p in loaded.model.policy.parameters()} == {"cpu"}
    (tmp_path / "gpu").mkdir()
    with _saved_as_cuda(monkeypatch):
        pt = export_policy(
            loaded.model, config_json(loaded.config), tmp_path / "nav.pt", half=False
        )
        loaded.model.save(tmp_path / "gpu" / "model.zip")
    with pytest.raises(RuntimeError, match="CUDA"):  # what a plain torch.load does here
        torch.load(pt, weights_only=True)
    RunFolder(tmp_path / "gpu").write_config(loaded.config)
    obs = np.random.default_rng(0).normal(size=loaded.model.observation_space.shape)
    want = loaded.model.predict(obs.astype(np.float32), deterministic=True)[0]
    for path in (pt, tmp_path / "gpu" / "model.zip"):
        again = load_policy(path, device="cpu")
        assert {p.device.type for p in again.model.policy.parameters()} == {"cpu"}
        got = again.predict(obs.astype(np.float32))[0]
        np.testing.assert_allclose(got, want, atol=1e-6)


def test_encoder_and_segmenter_training_on_the_cpu_device(tmp_path):
    from kvd.agents.encoders import FrozenEncoder
    from kvd.perception.segmentation.dataset import PatchConfig
    from kvd.perception.segmentation.train import SegTrainConfig, train_segmenter

    enc = FrozenEncoder("test-cnn", device="cpu")
    img = np.random.default_rng(0).integers(0, 255, (40, 40, 3), dtype=np.uint8)
    assert enc.device.type == "cpu" and enc.encode(img).shape == (16,)
    np.testing.assert_array_equal(enc.encode(img), FrozenEncoder("test-cnn").encode(img))
    rng = np.random.default_rng(0)
    images = [rng.normal(size=(48, 48)).astype(np.float32) for _ in range(2)]
    targets = [(im > 0.5).astype(np.float32) for im in images]
    cfg = SegTrainConfig(
        epochs=1,
        iterations_per_epoch=2,
        batch_size=2,
        patch=PatchConfig(patch_px=32),
        base_channels=4,
        working_width_px=48,
    )
    summary = train_segmenter(cfg, tmp_path, progress=False, data=(images, targets), device="cpu")
    state = torch.load(summary["weights"], weights_only=True)["state_dict"]
    assert {v.device.type for v in state.values()} == {"cpu"}
