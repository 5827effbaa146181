"""Pickled weight files load only when shipped, trained here, or trusted (issue 33, item 6)."""

import shutil

import pytest

from kvd.perception import trust
from kvd.perception.weights import SHIPPED_TIP_WEIGHTS


def test_only_shipped_registered_or_trusted_weights_are_unpickled(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv(trust.TRUST_ENV, raising=False)
    copy = tmp_path / "copy.pt"
    shutil.copyfile(SHIPPED_TIP_WEIGHTS, copy)
    trust.check_trusted(copy)  # the shipped file, by content, wherever it is
    foreign = tmp_path / "foreign.pt"
    foreign.write_bytes(SHIPPED_TIP_WEIGHTS.read_bytes() + b"\0")
    with pytest.raises(trust.UntrustedWeightsError, match="--trust-pickle"):
        trust.check_trusted(foreign)
    trust.register_trusted(foreign)  # what kvd's own training does with what it writes
    trust.check_trusted(foreign)
    other = tmp_path / "other.pt"
    other.write_bytes(b"not weights")
    with pytest.raises(trust.UntrustedWeightsError):
        trust.check_trusted(other)
    monkeypatch.setenv(trust.TRUST_ENV, "1")  # kvd --trust-pickle
    trust.check_trusted(other)


def test_the_detector_refuses_foreign_weights_before_unpickling(tmp_path, monkeypatch):
    from kvd.perception.tip import YoloTipDetector

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.delenv(trust.TRUST_ENV, raising=False)
    crafted = tmp_path / "crafted.pt"
    crafted.write_bytes(b"\x80\x04crafted")
    with pytest.raises(trust.UntrustedWeightsError):
        YoloTipDetector(crafted)
