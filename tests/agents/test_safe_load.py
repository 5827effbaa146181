"""Model zips load without running code from them (issue 33, item 6)."""

import base64
import json
import os
import pickle
import zipfile

import pytest

from kvd.agents.safe_load import UntrustedFileError, custom_objects
from tests.helpers import train_tiny_policy


class _Payload:
    """Pickles to a call of os.system: what a crafted model file would hold."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _crafted(src, dst, marker):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            raw = zin.read(item.filename)
            if item.filename == "data":
                data = json.loads(raw)
                evil = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
                data["observation_space"] = {":type:": "x", ":serialized:": evil}
                raw = json.dumps(data).encode()
            zout.writestr(item, raw)


def test_a_policy_zip_loads_and_a_crafted_one_runs_nothing(tmp_path):
    from kvd.agents.loading import load_policy

    run = train_tiny_policy(tmp_path / "run", variant="state")
    good = load_policy(run)  # a kvd run's own zip: every pickled attribute is allowed
    assert good.model.observation_space.shape == (15,)
    objs = custom_objects(good.model_path)
    assert {"observation_space", "action_space", "policy_class"} <= set(objs)
    marker = tmp_path / "ran"
    bad = tmp_path / "bad" / "final_model.zip"
    bad.parent.mkdir()
    _crafted(good.model_path, bad, marker)
    (bad.parent / "config.yaml").write_text((run / "config.yaml").read_text())
    with pytest.raises(UntrustedFileError, match="observation_space.*posix.system|system"):
        load_policy(bad.parent)
    assert not marker.exists()  # nothing ran
    with pytest.raises(UntrustedFileError, match="trust_pickle"):
        custom_objects(bad)
    assert not marker.exists()
