"""The FR-UNet training loop both trainers share (``segmentation.loop``), its safe checkpoints,
the shared sim-frame cache, the import order of the segmentation modules, and the atomic writes
of the files a restart trusts."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import kvd.perception.segmentation.dataset as dataset_mod  # noqa: E402
from kvd.perception.segmentation import synthetic_frame  # noqa: E402
from kvd.perception.segmentation.dataset import (  # noqa: E402
    PatchConfig,
    PatchSampler,
    cached_working_frames,
    to_working,
)
from kvd.perception.segmentation.finetune import SegFinetuneConfig  # noqa: E402
from kvd.perception.segmentation.frunet import FRUNet, FRUNetConfig  # noqa: E402
from kvd.perception.segmentation.loop import (  # noqa: E402
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    FitSchedule,
    fit,
    load_checkpoint,
    train_iterations,
)
from kvd.perception.segmentation.train import SegTrainConfig  # noqa: E402

PERCEPTION = Path(dataset_mod.__file__).resolve().parents[1]
SCHEDULE = FitSchedule(
    epochs=2, iterations_per_epoch=2, batch_size=2, learning_rate=5e-3, weight_decay=0.0, seed=3
)


def _sampler() -> PatchSampler:
    rng = np.random.default_rng(0)
    pairs = [to_working(*synthetic_frame(rng, 48, 48), 48) for _ in range(2)]
    return PatchSampler([p[0] for p in pairs], [p[1] for p in pairs], PatchConfig(patch_px=32))


def _model() -> FRUNet:
    torch.manual_seed(0)
    return FRUNet(FRUNetConfig(base_channels=4))


def _run(ckpt: Path, **kwargs):
    return fit(_model(), _sampler(), SCHEDULE, ckpt, {"config": {"a": 1}}, progress=False, **kwargs)


def _killed_in_epoch_2():
    calls = []

    def steps(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return train_iterations(*args, **kwargs)

    return steps


def test_fit_resumes_where_it_stopped_and_stores_a_marked_plain_checkpoint(tmp_path):
    straight = _run(tmp_path / "a.pt", extra={"loss_before": 1.5})
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "b.pt", extra={"loss_before": 2.5}, steps=_killed_in_epoch_2())
    ckpt = torch.load(tmp_path / "b.pt", weights_only=True)  # plain values and tensors only
    assert (ckpt["format"], ckpt["version"], ckpt["epoch"]) == (
        CHECKPOINT_FORMAT,
        CHECKPOINT_VERSION,
        1,
    )
    resumed = _run(tmp_path / "b.pt", extra={"loss_before": 9.9})
    assert resumed.history == pytest.approx(straight.history, rel=1e-5)
    assert resumed.extra == {"loss_before": 2.5}  # the value stored when the run began
    assert len(resumed.history) == SCHEDULE.epochs


def test_an_unmarked_version_1_checkpoint_still_resumes(tmp_path):
    straight = _run(tmp_path / "a.pt")
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path / "b.pt", steps=_killed_in_epoch_2())
    old = torch.load(tmp_path / "b.pt", weights_only=True)
    del old["format"], old["version"]  # the layout kvd wrote before the marker
    torch.save(old, tmp_path / "b.pt")
    assert _run(tmp_path / "b.pt").history == pytest.approx(straight.history, rel=1e-5)


def _touch(path: str) -> None:  # what a crafted checkpoint would make the unpickler call
    Path(path).write_text("code ran")


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return _touch, (self.marker,)


def test_a_checkpoint_holding_other_objects_is_refused_without_running_code(tmp_path):
    marker = tmp_path / "ran.txt"
    path = tmp_path / "checkpoint.pt"
    torch.save({"config": {"a": 1}, "epoch": 1, "hook": _Payload(marker)}, path)
    with pytest.raises(ValueError, match="Python objects besides tensors"):
        load_checkpoint(path)
    with pytest.raises(ValueError, match="Python objects besides tensors"):
        _run(path)
    assert not marker.exists()


def test_train_and_finetune_refuse_a_crafted_checkpoint_in_their_out_folder(tmp_path):
    from kvd.perception.segmentation.finetune import finetune_segmenter
    from kvd.perception.segmentation.train import train_segmenter

    rng = np.random.default_rng(0)
    pairs = [synthetic_frame(rng, 48, 64) for _ in range(2)]
    data = (
        [to_working(f, m, 48)[0] for f, m in pairs],
        [to_working(f, m, 48)[1] for f, m in pairs],
    )
    small = dict(epochs=1, iterations_per_epoch=1, batch_size=2, patch=PatchConfig(patch_px=32))
    small |= dict(base_channels=4, working_width_px=48)
    marker = tmp_path / "ran.txt"
    for name in ("train", "finetune"):
        (tmp_path / name).mkdir()
        torch.save({"config": {}, "hook": _Payload(marker)}, tmp_path / name / "checkpoint.pt")
    with pytest.raises(ValueError, match="Python objects"):
        train_segmenter(SegTrainConfig(**small), tmp_path / "train", progress=False, data=data)
    with pytest.raises(ValueError, match="Python objects"):
        cfg = SegFinetuneConfig(init="scratch", **small)
        finetune_segmenter(cfg, pairs, tmp_path / "finetune", progress=False)
    assert not marker.exists()


def test_foreign_damaged_newer_or_other_run_checkpoints_are_refused(tmp_path):
    path = tmp_path / "c.pt"
    torch.save({"format": "something-else"}, path)
    with pytest.raises(ValueError, match="not a kvd FR-UNet training checkpoint"):
        load_checkpoint(path)
    torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION + 1}, path)
    with pytest.raises(ValueError, match="update kvd"):
        load_checkpoint(path)
    _run(tmp_path / "d.pt")
    data = bytearray((tmp_path / "d.pt").read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="FR-UNet checkpoint"):
        load_checkpoint(path)
    with pytest.raises(ValueError, match=r"different run \(config differs\)"):
        fit(_model(), _sampler(), SCHEDULE, tmp_path / "d.pt", {"config": {"a": 2}}, progress=False)


def test_schedule_of_both_run_configs():
    s = FitSchedule.of(SegTrainConfig(epochs=3, iterations_per_epoch=5, learning_rate=0.01))
    assert (s.epochs, s.iterations_per_epoch, s.learning_rate, s.total, s.rng_salt) == (
        3,
        5,
        0.01,
        15,
        (),
    )
    f = SegFinetuneConfig(epochs=2, seed=4)
    s = FitSchedule.of(f, learning_rate=f.lr, rng_salt=(7,))
    assert (s.learning_rate, s.seed, s.rng_salt, s.batch_size) == (5e-4, 4, (7,), f.batch_size)


def test_the_sim_frame_cache_is_written_atomically_and_reused(tmp_path, monkeypatch):
    rng = np.random.default_rng(1)
    frames = [synthetic_frame(rng, 40, 60) for _ in range(2)]
    renders = []

    def fake_sim_frames(seeds, scale, progress=False, desc=""):
        renders.append(list(seeds))
        return frames

    monkeypatch.setattr(dataset_mod, "sim_frames", fake_sim_frames)
    cache = tmp_path / "frames.npz"
    real_savez = np.savez_compressed

    def killed_mid_write(file, **arrays):
        file.write(b"PK\x03\x04 half an archive")
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        cached_working_frames(cache, [1, 2], 30)
    assert not cache.exists() and list(tmp_path.iterdir()) == []
    monkeypatch.setattr(np, "savez_compressed", real_savez)
    images, targets = cached_working_frames(cache, [1, 2], 30)
    again = cached_working_frames(cache, [1, 2], 30)
    assert len(renders) == 2  # the second full call read the cache
    assert len(images) == 2 and images[0].shape == (20, 30) and targets[0].dtype == np.float32
    np.testing.assert_array_equal(again[0][1], images[1])
    np.testing.assert_array_equal(np.load(cache)["seeds"], [1, 2])


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at module level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return found


def test_the_segmentation_modules_import_each_other_without_a_circle():
    package = "kvd.perception.segmentation"
    folder = PERCEPTION / "segmentation"
    graph = {
        f"{package}.{p.stem}": {m for m in _imports(p) if m.startswith(package + ".")}
        for p in folder.glob("*.py")
        if p.stem != "__init__"
    }
    assert f"{package}.train" not in graph[f"{package}.infer"]

    def visit(node: str, path: tuple[str, ...]) -> None:
        assert node not in path, f"import circle: {' -> '.join((*path, node))}"
        for nxt in graph.get(node, ()):
            visit(nxt, (*path, node))

    for module in graph:
        visit(module, ())


TRUSTED_WRITERS = [
    "segmentation/train.py",
    "segmentation/finetune.py",
    "segmentation/dataset.py",
    "segmentation/loop.py",
    "segmentation/weights.py",
    "tip/finetune.py",
    "tip/train.py",
    "model_card.py",
]


DATASET_WRITERS = {"write_labelled_dataset", "mine_hard_negatives"}


@pytest.mark.parametrize("name", TRUSTED_WRITERS)
def test_files_a_restart_trusts_are_written_through_kvd_atomic(name):
    """No in-place write (``Path.write_text``, ``shutil.copyfile``, ``torch.save`` or
    ``np.savez`` to a name) in the modules that write checkpoints, caches, weights, run
    markers and cards: each goes through :mod:`kvd.atomic`."""
    tree = ast.parse((PERCEPTION / name).read_text())
    # Writers of a YOLO dataset folder: rewritten whole whenever a run restarts before its
    # training began, so a half-written file there is never trusted.
    tree.body = [n for n in tree.body if getattr(n, "name", None) not in DATASET_WRITERS]
    handles = set()  # names bound by `with atomic_write(...) as NAME`
    for node in ast.walk(tree):
        if isinstance(node, ast.With):
            for item in node.items:
                call = item.context_expr
                if (
                    isinstance(call, ast.Call)
                    and getattr(call.func, "id", None) == "atomic_write"
                    and isinstance(item.optional_vars, ast.Name)
                ):
                    handles.add(item.optional_vars.id)
    bad = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Attribute):
            continue
        attr, owner = node.func.attr, getattr(node.func.value, "id", None)
        if attr in ("write_text", "write_bytes") or (
            owner == "shutil" and attr in ("copyfile", "copy", "copy2")
        ):
            bad.append(f"{attr} at line {node.lineno}")
        elif attr in ("save", "savez", "savez_compressed") and owner in ("torch", "np"):
            first = node.args[0] if node.args else None
            if not (isinstance(first, ast.Name) and first.id in handles):
                bad.append(f"{owner}.{attr} at line {node.lineno}")
    assert not bad, f"{name} writes in place: {bad}"
