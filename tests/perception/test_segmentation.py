"""Tests of kvd.perception.segmentation: FR-UNet, DTI, metrics, training, shipped weights."""

from __future__ import annotations

import importlib.util
import subprocess
import sys

import numpy as np
import pytest
from scipy import ndimage
from skimage.filters import apply_hysteresis_threshold

from kvd.perception.segmentation.postprocess import (
    cl_dice,
    dice,
    dual_threshold_iteration,
    largest_component,
)

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from kvd.perception.segmentation.dataset import (  # noqa: E402
    PatchConfig,
    PatchSampler,
    eval_seeds,
    synthetic_frame,
    to_working,
    training_seeds,
)
from kvd.perception.segmentation.frunet import (  # noqa: E402
    FRUNet,
    FRUNetConfig,
    count_parameters,
    pad_to_multiple,
)
from kvd.perception.segmentation.infer import (  # noqa: E402
    DEFAULT_WEIGHTS,
    VesselSegmenter,
    evaluate_segmentation,
)
from kvd.perception.segmentation.train import (  # noqa: E402
    SegTrainConfig,
    bce_dice_loss,
    save_weights,
    train_iterations,
    train_segmenter,
)

# ---------------------------------------------------------------------------- model


@pytest.mark.parametrize("base", [32, 8])
def test_frunet_output_shape_on_odd_size_after_padding(base: int) -> None:
    model = FRUNet(FRUNetConfig(base_channels=base)).eval()
    x = torch.randn(2, 1, 100, 76)
    xp, (h, w) = pad_to_multiple(x)
    assert xp.shape[-2:] == (104, 80) and (h, w) == (100, 76)
    with torch.no_grad():
        y = model(xp)[..., :h, :w]
    assert y.shape == (2, 1, 100, 76)
    assert torch.isfinite(y).all()


def test_published_width_has_the_published_parameter_count_scale() -> None:
    # Base 32 is the published FR-UNet (~5.7 M parameters); halving the width quarters it.
    n32 = count_parameters(FRUNet(FRUNetConfig(base_channels=32)))
    n16 = count_parameters(FRUNet(FRUNetConfig(base_channels=16)))
    assert 5.0e6 < n32 < 6.5e6
    assert 3.5 < n32 / n16 < 4.5


def test_frunet_unpadded_odd_size_is_rejected() -> None:
    model = FRUNet(FRUNetConfig(base_channels=4)).eval()
    with pytest.raises(RuntimeError), torch.no_grad():
        model(torch.randn(1, 1, 100, 76))


def test_last_head_only_differs_from_average() -> None:
    torch.manual_seed(0)
    avg = FRUNet(FRUNetConfig(base_channels=4, dropout=0.0)).eval()
    last = FRUNet(FRUNetConfig(base_channels=4, dropout=0.0, average_outputs=False)).eval()
    last.load_state_dict(avg.state_dict())
    x = torch.randn(1, 1, 32, 32)
    with torch.no_grad():
        assert not torch.allclose(avg(x), last(x))
        assert torch.allclose(last(x), avg.heads[4](_last_features(avg, x)), atol=1e-5)


def _last_features(model: FRUNet, x: torch.Tensor) -> torch.Tensor:
    feats = {}

    def keep(module, inputs, output) -> None:
        feats["x"] = output[0]

    handle = model.l1[6].register_forward_hook(keep)
    model(x)
    handle.remove()
    return feats["x"]


@pytest.mark.parametrize(
    "kwargs", [{"base_channels": 0}, {"dropout": 1.0}, {"in_channels": 0}, {"base_channels": 999}]
)
def test_frunet_config_validation_names_the_field(kwargs: dict) -> None:
    field = next(iter(kwargs))
    with pytest.raises(ValueError, match=field):
        FRUNetConfig(**kwargs)


# ---------------------------------------------------------------------------- DTI


@pytest.mark.parametrize("seed", range(5))
def test_dti_4_connected_equals_skimage_hysteresis(seed: int) -> None:
    rng = np.random.default_rng(seed)
    p = ndimage.gaussian_filter(rng.random((80, 90)), 1.5)
    p = (p - p.min()) / (p.max() - p.min())  # continuous values: > and >= agree
    ours = dual_threshold_iteration(p, high=0.6, low=0.4, connectivity=1)
    ref = apply_hysteresis_threshold(p, 0.4, 0.6)
    assert ours.any() and not ours.all()
    np.testing.assert_array_equal(ours, ref)


def _iterated_dilation(p: np.ndarray, high: float, low: float) -> np.ndarray:
    # The literal "iteration": grow the seeds by 8-neighbourhood dilation within the weak mask.
    weak, grown = p >= low, p >= high
    while True:
        nxt = ndimage.binary_dilation(grown, structure=np.ones((3, 3), bool)) & weak
        if (nxt == grown).all():
            return grown
        grown = nxt


@pytest.mark.parametrize("seed", range(5))
def test_dti_8_connected_equals_iterated_growth_and_contains_skimage(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    p = ndimage.gaussian_filter(rng.random((70, 60)), 1.0)
    p = (p - p.min()) / (p.max() - p.min())
    ours = dual_threshold_iteration(p, high=0.5, low=0.3)
    np.testing.assert_array_equal(ours, _iterated_dilation(p, 0.5, 0.3))
    four = apply_hysteresis_threshold(p, 0.3, 0.5)
    assert (ours | four).sum() == ours.sum()  # 8-connected growth reaches at least as far


def test_dti_seeds_from_high_not_low() -> None:
    # A weak-only blob (0.3 <= p < 0.5) must vanish; the public code's fast DTI keeps it.
    p = np.zeros((20, 20))
    p[2:6, 2:6] = 0.4  # weak, no seed
    p[10:15, 10:15] = 0.4
    p[12, 12] = 0.9  # seed
    p[15, 15] = 0.35  # diagonal neighbour: joins only with 8-connectivity
    mask = dual_threshold_iteration(p)
    assert not mask[2:6, 2:6].any()
    assert mask[10:15, 10:15].all() and mask[15, 15]
    assert not dual_threshold_iteration(p, connectivity=1)[15, 15]


def test_dti_rejects_bad_thresholds() -> None:
    with pytest.raises(ValueError, match="low"):
        dual_threshold_iteration(np.zeros((4, 4)), high=0.3, low=0.5)


def test_largest_component_keeps_the_tree_and_drops_corner_blobs() -> None:
    mask = np.zeros((30, 30), bool)
    mask[5:25, 10:14] = True  # the "tree"
    mask[12, 14:20] = True  # a branch, 8-connected to it
    mask[26, 21] = True  # an isolated speck
    mask[0:4, 0:4] = True  # a corner blob (16 px)
    kept = largest_component(mask)
    assert kept[5:25, 10:14].all() and kept[12, 14:20].all()
    assert not kept[0:4, 0:4].any() and not kept[26, 21]
    assert not largest_component(np.zeros((5, 5), bool)).any()


# ---------------------------------------------------------------------------- metrics


def test_dice_on_hand_made_masks() -> None:
    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    a[0:4, :] = True  # 40 px
    b[2:6, :] = True  # 40 px, 20 shared
    assert dice(a, b) == pytest.approx(0.5)
    assert dice(a, a) == 1.0
    assert dice(a, ~a) == 0.0
    assert dice(np.zeros((3, 3), bool), np.zeros((3, 3), bool)) == 1.0


def test_cldice_punishes_a_broken_vessel_more_than_a_thin_one() -> None:
    truth = np.zeros((40, 100), bool)
    truth[15:25, 5:95] = True
    thinner = np.zeros_like(truth)
    thinner[17:23, 5:95] = True  # same topology, fewer pixels
    broken = truth.copy()
    broken[:, 45:55] = False  # cut in two
    assert cl_dice(truth, truth) == pytest.approx(1.0)
    assert cl_dice(thinner, truth) == pytest.approx(1.0, abs=0.02)
    assert dice(thinner, truth) < 0.8
    assert cl_dice(broken, truth) < 0.95
    assert cl_dice(np.zeros_like(truth), truth) == 0.0


# ---------------------------------------------------------------------------- data


def test_patch_sampler_keeps_image_and_target_aligned() -> None:
    rng = np.random.default_rng(0)
    frame, mask = synthetic_frame(rng, 64, 80)
    image = np.where(mask, 1.0, -1.0).astype(np.float32)  # image encodes its own target
    sampler = PatchSampler([image], [mask.astype(np.float32)], PatchConfig(32, 0.5, 0.0))
    xs, ys = sampler.sample(rng, 16)
    assert xs.shape == ys.shape == (16, 1, 32, 32)
    np.testing.assert_array_equal(xs > 0, ys > 0.5)
    assert 0 < ys.mean() < 1


def test_to_working_gives_soft_targets_and_zscore() -> None:
    frame, mask = synthetic_frame(np.random.default_rng(1), 96, 128)
    image, target = to_working(frame, mask, 32)
    assert image.shape == target.shape == (24, 32)
    assert abs(float(image.mean())) < 1e-4 and abs(float(image.std()) - 1) < 1e-3
    assert target.min() >= 0 and target.max() <= 1
    assert ((target > 0) & (target < 1)).any()  # boundary pixels are fractional
    assert target.mean() == pytest.approx(mask.mean(), abs=0.01)


def test_train_and_eval_seeds_are_disjoint() -> None:
    train = set()
    for s in range(50):
        train |= set(training_seeds(s, 10))
    assert not train & set(eval_seeds(20))
    with pytest.raises(ValueError, match="seed"):
        training_seeds(-1, 10)


def test_train_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="epochs"):
        SegTrainConfig(epochs=0)
    with pytest.raises(ValueError, match="patch_px"):
        PatchConfig(patch_px=100)


# ---------------------------------------------------------------------------- training


def _synthetic_data(n: int = 2, size: int = 64) -> tuple[list, list]:
    rng = np.random.default_rng(0)
    pairs = [to_working(*synthetic_frame(rng, size, size), size) for _ in range(n)]
    return [p[0] for p in pairs], [p[1] for p in pairs]


def test_tiny_training_run_lowers_the_loss() -> None:
    images, targets = _synthetic_data()
    sampler = PatchSampler(images, targets, PatchConfig(patch_px=48))
    torch.manual_seed(0)
    model = FRUNet(FRUNetConfig(base_channels=4, dropout=0.0))
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    xs, ys = sampler.sample(np.random.default_rng(1), 4)
    model.train()
    with torch.no_grad():
        before = float(bce_dice_loss(model(torch.from_numpy(xs)), torch.from_numpy(ys)))
    losses = train_iterations(model, optimizer, sampler, np.random.default_rng(2), 25, 4)
    model.train()
    with torch.no_grad():
        after = float(bce_dice_loss(model(torch.from_numpy(xs)), torch.from_numpy(ys)))
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5])
    assert after < 0.6 * before


def test_loss_runs_on_cpu_tensors_and_is_low_for_a_perfect_prediction() -> None:
    target = (torch.rand(1, 1, 16, 16) > 0.5).float()
    perfect = bce_dice_loss((target * 2 - 1) * 20, target)
    wrong = bce_dice_loss((1 - target * 2) * 20, target)
    assert float(perfect) < 0.01 < 1.0 < float(wrong)


def test_train_segmenter_resumes_from_checkpoint(tmp_path, monkeypatch) -> None:
    import kvd.perception.segmentation.train as train_mod

    data = _synthetic_data(2, 48)
    cfg = SegTrainConfig(
        epochs=2,
        iterations_per_epoch=2,
        batch_size=2,
        patch=PatchConfig(patch_px=32),
        base_channels=4,
        working_width_px=48,
    )
    real = train_mod.train_iterations
    calls = []

    def killed_in_epoch_2(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # the run dies during its second epoch
        return real(*args, **kwargs)

    monkeypatch.setattr(train_mod, "train_iterations", killed_in_epoch_2)
    with pytest.raises(KeyboardInterrupt):
        train_segmenter(cfg, tmp_path / "a", progress=False, data=data)
    monkeypatch.undo()
    assert torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=False)["epoch"] == 1
    resumed = train_segmenter(cfg, tmp_path / "a", progress=False, data=data)
    straight = train_segmenter(cfg, tmp_path / "b", progress=False, data=data)
    assert len(resumed["loss_history"]) == 2
    assert resumed["loss_history"] == pytest.approx(straight["loss_history"], rel=1e-5)
    one = SegTrainConfig(**{**cfg.__dict__, "epochs": 1})
    with pytest.raises(ValueError, match="different run"):
        train_segmenter(one, tmp_path / "b", progress=False, data=data)


# ---------------------------------------------------------------------------- inference


def test_missing_weights_give_a_clear_error(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="train-seg"):
        VesselSegmenter(tmp_path / "nope.pt")


def test_saved_weights_round_trip_and_segment_any_frame_size(tmp_path) -> None:
    torch.manual_seed(0)
    model = FRUNet(FRUNetConfig(base_channels=4)).eval()
    path = save_weights(model, tmp_path / "w.pt", working_width_px=40)
    seg = VesselSegmenter(path)
    frame, mask = synthetic_frame(np.random.default_rng(3), 90, 130)
    prob = seg.probabilities(frame)
    assert prob.shape == frame.shape and prob.dtype == np.float32
    assert 0 <= prob.min() and prob.max() <= 1
    assert seg.segment(frame).shape == frame.shape
    metrics = evaluate_segmentation(seg, frames=[(frame, mask)])
    assert set(metrics) >= {"seg_dice", "seg_cldice", "seg_ms"}


def test_package_import_does_not_import_torch() -> None:
    code = (
        "import sys, kvd.perception, kvd.perception.segmentation as s; "
        "assert 'torch' not in sys.modules; s.dice; assert 'torch' not in sys.modules"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


_HAVE_SIM = (
    importlib.util.find_spec("kvd.phantom.phantom") is not None
    and importlib.util.find_spec("kvd.sim.camera") is not None
)


@pytest.mark.skipif(not _HAVE_SIM, reason="needs kvd.phantom.Phantom and kvd.sim.camera")
def test_shipped_weights_segment_an_unseen_phantom() -> None:
    from kvd.perception.segmentation.dataset import sim_frame

    assert DEFAULT_WEIGHTS.is_file(), "shipped weights missing"
    seg = VesselSegmenter()
    frame, mask = sim_frame(eval_seeds(20)[-1] + 7)  # not used in training nor in the eval set
    pred = seg.segment(frame)
    assert dice(pred, mask) >= 0.9
