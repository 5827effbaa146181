"""The phantom pool: build/load round trip, resume, stale-cache rebuild, seed rules, specs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from kvd.phantom import Phantom
from kvd.phantom.pool import (
    MANIFEST,
    PhantomPool,
    StalePhantomError,
    check_phantom,
    file_name,
    generator_fingerprint,
    parse_phantoms,
    source_digest,
)
from kvd.seeds import check_training_seeds


def test_fingerprint_ignores_docstrings_and_comments_but_not_code():
    code = 'def f(x):\n    """Double."""\n    return 2 * x  # twice\n'
    same = "def f(x):\n    # a comment\n    return 2 * x\n"
    other = "def f(x):\n    return 3 * x\n"
    assert source_digest(code) == source_digest(same) != source_digest(other)
    fp = generator_fingerprint()
    assert len(fp) == 12 and int(fp, 16) >= 0


def test_pool_round_trip_manifest_and_resume(phantom_pool):
    assert phantom_pool.seeds() == [0, 1, 2]
    for seed in (0, 2):
        path = phantom_pool.path(seed)
        assert path.name == file_name(seed) and path.is_file()
        assert phantom_pool.load(seed, build_missing=False).equals(Phantom.random(seed))
    manifest = json.loads((phantom_pool.folder / MANIFEST).read_text())
    assert manifest["generator"] == generator_fingerprint()
    assert manifest["phantoms"]["1"]["arch_type"] == Phantom.random(1).arch_type
    assert phantom_pool.arch_types() == {s: Phantom.random(s).arch_type for s in range(3)}
    again = phantom_pool.build(range(3), jobs=1, progress=False, log=None)
    assert again.built == [] and again.present == [0, 1, 2]  # resumes: nothing rebuilt
    with pytest.raises(FileNotFoundError, match="kvd phantoms build"):
        phantom_pool.load(7, build_missing=False)


def test_stale_phantoms_are_rebuilt_never_reused(phantom_pool, tmp_path):
    folder = tmp_path / "pool"
    shutil.copytree(phantom_pool.folder, folder)
    pool = PhantomPool(folder)
    pool.fingerprint = "0123456789ab"  # the generator changed since the pool was built
    assert pool.seeds() == [] and pool.stale_seeds() == [0, 1, 2]
    report = pool.build([1], jobs=1, progress=False, log=None)
    assert report.removed_stale == 3 and report.built == [1]
    assert [p.name for p in folder.glob("random_*.npz")] == [file_name(1, "0123456789ab")]
    assert json.loads((folder / MANIFEST).read_text())["generator"] == "0123456789ab"
    # A file under this generator's name whose content says another generator is refused.
    fresh = PhantomPool(folder)
    fresh.fingerprint = "ffffffffffff"
    shutil.copy(phantom_pool.path(2), fresh.path(2))
    with pytest.raises(StalePhantomError, match="generator"):
        fresh.load(2, build_missing=False)


def test_parallel_build_in_worker_processes(tmp_path):
    pool = PhantomPool(tmp_path / "p")
    report = pool.build([5, 6], jobs=2, progress=False, log=None)
    assert report.built == [5, 6] and pool.seeds() == [5, 6]
    assert not list(pool.folder.glob(".*tmp*"))  # written atomically: no temporaries left
    assert pool.load(6).equals(Phantom.random(6))


def test_env_draws_from_the_pool_with_a_bounded_cache(phantom_pool):
    from kvd.config import EnvConfig
    from kvd.envs import make

    base = EnvConfig(camera={"render_width_px": 306, "render_height_px": 256})
    pool = str(phantom_pool.folder)
    env = make(base.replace(phantoms={"seeds": (0, 3), "pool": pool, "cache_size": 2}))
    seen = set()
    for s in range(6):
        obs, info = env.reset(seed=s)
        names = phantom_pool.manifest()["phantoms"]
        assert info["phantom"] == names[str(info["phantom_seed"])]["name"]
        assert env.unwrapped.platform.phantom.name == info["phantom"]
        seen.add(info["phantom_seed"])
        assert len(env._worlds) <= 2 and np.isfinite(info["path_length_mm"])
    assert len(seen) >= 2
    # phantom_repeat: a drawn phantom serves that many episodes; a reset with a seed draws.
    env = make(base.replace(phantoms={"seeds": (0, 3), "pool": pool, "repeat": 3}))
    env.reset(seed=1)
    drawn = [env.phantom_seed] + [env.reset()[1]["phantom_seed"] for _ in range(5)]
    assert drawn[0] == drawn[1] == drawn[2] and drawn[3] == drawn[4] == drawn[5]


def test_training_seed_rules_and_specs(tmp_path):
    check_training_seeds(0, 10_000)
    check_training_seeds(100_000, 100_010)
    with pytest.raises(ValueError, match="10000-10004.*reserved"):
        check_training_seeds(9_000, 10_005)
    from kvd.config import ConfigError, PhantomsConfig, TrainConfig, from_dict

    with pytest.raises(ValueError, match="20000-20099.*reserved"):
        PhantomsConfig(seeds=(20_000, 20_100))
    with pytest.raises(ConfigError, match="reserved"):  # also in a run's config file
        from_dict(TrainConfig, {"target": "LSA", "env": {"phantom_seeds": [20_000, 20_100]}})
    s = parse_phantoms("random:0-1000")
    assert s.seeds == (0, 1000) and s.seed_list[-1] == 999 and s.folder is None
    assert parse_phantoms("random:7").seeds == (7, 8)
    assert parse_phantoms("arch-II").name == "arch-II"
    for bad in ("random:5-5", "random:x", "arch-IV"):
        with pytest.raises(ValueError, match="--phantoms"):
            parse_phantoms(bad)
    with pytest.raises(ValueError, match="no phantoms"):
        parse_phantoms(f"pool:{tmp_path}")


def test_pool_spec_needs_one_range(phantom_pool, tmp_path):
    assert parse_phantoms(f"pool:{phantom_pool.folder}").seeds == (0, 3)
    gapped = tmp_path / "gapped"
    gapped.mkdir()
    for seed in (0, 2):
        shutil.copy(phantom_pool.path(seed), gapped / phantom_pool.path(seed).name)
    with pytest.raises(ValueError, match="gaps"):
        parse_phantoms(f"pool:{gapped}")


def test_check_phantom_finds_a_start_outside_the_lumen():
    p = Phantom.named("arch-I")
    assert check_phantom(p) == []
    p.start_position_mm = p.start_position_mm + np.array([100.0, 0.0, 0.0])
    assert any("start" in m for m in check_phantom(p))
