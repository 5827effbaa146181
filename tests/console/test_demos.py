"""Demonstration records: the info table Minari stores, and the install line when it is missing."""

from __future__ import annotations

import builtins

import numpy as np
import pytest

from kvd.config import EnvConfig
from kvd.console.demos import MINARI_HINT, env_name, infos_table, require_minari


def test_infos_take_the_union_of_keys_with_typed_fill_values():
    infos = [
        {"target": "LSA", "tip_px": np.array([1.0, 2.0]), "actor": "reset"},
        {"tip_px": np.array([3.0, 4.0]), "is_success": False, "step": 1, "actor": "operator"},
    ]
    t = infos_table(infos)
    assert t["target"] == ["LSA", ""]
    assert t["is_success"] == [False, False]
    assert t["step"] == [-1, 1]
    assert np.allclose(t["tip_px"][1], [3.0, 4.0])
    assert set(t) == {"target", "tip_px", "actor", "is_success", "step"}


def test_env_names_follow_the_registered_ids():
    assert env_name(EnvConfig()) == "GuidewireNav"
    assert env_name(EnvConfig(observation={"variant": "kvd+state"})) == "GuidewireNavState"
    assert env_name(EnvConfig(observation={"variant": "baseline"})) == "GuidewireNavRaw"
    assert env_name(EnvConfig(observation={"variant": "pc+eo"})) == "GuidewireNavExplicit"


def test_missing_minari_says_how_to_install_it(monkeypatch):
    real_import = builtins.__import__

    def no_minari(name, *args, **kwargs):
        if name == "minari":
            raise ImportError("No module named 'minari'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_minari)
    with pytest.raises(ImportError) as exc:
        require_minari()
    assert MINARI_HINT in str(exc.value) and "--no-demos" in str(exc.value)
