"""Loading stable-baselines3 zips without running code from them.

An SB3 ``.zip`` keeps its tensors in ``.pth`` members (SB3 reads them with ``weights_only=True``)
and its other attributes in a JSON ``data`` member, some of them cloudpickled: the spaces, the
policy class and its keywords, the train frequency, the schedule, a few arrays. ``SAC.load``
unpickles those with cloudpickle, so a crafted file runs code before anything can check it.
Here each pickled attribute is read by a restricted unpickler that only builds the classes a
kvd policy file holds (:data:`ALLOWED_GLOBALS`) and handed to SB3 as ``custom_objects``, so SB3
unpickles nothing. A file that needs anything else is refused with the name it asked for
(``trust_pickle=True`` loads it the SB3 way, for files from a source you trust).
"""

from __future__ import annotations

import base64
import io
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

#: (module, name) of everything a kvd policy's pickled attributes may refer to: spaces, numpy
#: arrays and generators, the SB3 classes of SAC, kvd's features extractors, torch activations.
ALLOWED_GLOBALS = frozenset(
    {
        ("collections", "deque"),
        ("collections", "OrderedDict"),
        ("builtins", "slice"),
        ("numpy", "dtype"),
        ("numpy", "ndarray"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
        ("numpy.random._pickle", "__generator_ctor"),
        ("numpy.random._pickle", "__bit_generator_ctor"),
        ("numpy.random._pickle", "__randomstate_ctor"),
        ("numpy.random._pcg64", "PCG64"),
        ("numpy.random._mt19937", "MT19937"),
        ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
        ("numpy.random.bit_generator", "SeedSequence"),
        ("gymnasium.spaces.box", "Box"),
        ("gymnasium.spaces.dict", "Dict"),
        ("gymnasium.spaces.discrete", "Discrete"),
        ("stable_baselines3.sac.policies", "SACPolicy"),
        ("stable_baselines3.sac.policies", "MlpPolicy"),
        ("stable_baselines3.sac.policies", "CnnPolicy"),
        ("stable_baselines3.sac.policies", "MultiInputPolicy"),
        ("stable_baselines3.common.buffers", "ReplayBuffer"),
        ("stable_baselines3.common.buffers", "DictReplayBuffer"),
        ("stable_baselines3.common.type_aliases", "TrainFreq"),
        ("stable_baselines3.common.type_aliases", "TrainFrequencyUnit"),
        ("stable_baselines3.common.utils", "FloatSchedule"),
        ("stable_baselines3.common.utils", "ConstantSchedule"),
        ("stable_baselines3.common.utils", "LinearSchedule"),
        ("stable_baselines3.common.torch_layers", "FlattenExtractor"),
        ("stable_baselines3.common.torch_layers", "NatureCNN"),
        ("stable_baselines3.common.torch_layers", "CombinedExtractor"),
        ("kvd.agents.policies", "NormalizedFeatures"),
        ("kvd.agents.policies", "ProjectedFeatures"),
        ("torch.nn.modules.activation", "ReLU"),
        ("torch.nn.modules.activation", "Tanh"),
    }
)


#: Classes that moved: zips written before the move name the old place.
RENAMED = {
    ("kvd.agents.sac", "ProjectedFeatures"): ("kvd.agents.policies", "ProjectedFeatures"),
    ("kvd.agents.sac", "NormalizedFeatures"): ("kvd.agents.policies", "NormalizedFeatures"),
}


class UntrustedFileError(ValueError):
    """A model file whose pickled attributes refer to something a kvd policy does not hold."""


class _Restricted(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        module, name = RENAMED.get((module, name), (module, name))
        if (module, name) not in ALLOWED_GLOBALS:
            raise UntrustedFileError(f"{module}.{name}")
        return super().find_class(module, name)


def custom_objects(model_zip: str | Path) -> dict[str, Any]:
    """Every pickled attribute of an SB3 zip, unpickled with :data:`ALLOWED_GLOBALS` only.

    Raises:
        UntrustedFileError: An attribute refers to anything else (the message names it).
        ValueError: Not an SB3 zip.
    """
    p = Path(model_zip)
    try:
        with zipfile.ZipFile(p) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, OSError, ValueError) as exc:
        raise ValueError(f"{p} is not an SB3 model zip: {exc}") from None
    out: dict[str, Any] = {}
    for key, item in data.items():
        if not (isinstance(item, dict) and ":serialized:" in item):
            continue
        try:
            raw = base64.b64decode(item[":serialized:"].encode())
            out[key] = _Restricted(io.BytesIO(raw)).load()
        except UntrustedFileError as exc:
            raise UntrustedFileError(
                f"{p}: its attribute {key!r} refers to {exc}, which no kvd policy holds; loading "
                "it would run code from the file. Load it with trust_pickle (--trust-pickle) only "
                "if you trust where it came from, or export it with `kvd export-policy` where "
                "you trust it"
            ) from None
        except Exception as exc:  # truncated or foreign pickles raise many kinds
            raise ValueError(f"{p}: its attribute {key!r} does not load: {exc!r}") from None
    return out


def load_sac(model_zip: str | Path, *, trust_pickle: bool = False, **kwargs: Any) -> Any:
    """``SAC.load`` of a zip, unpickling nothing but :data:`ALLOWED_GLOBALS` (``trust_pickle``:
    SB3's own loading, which runs whatever the file holds)."""
    from stable_baselines3 import SAC

    if trust_pickle:
        return SAC.load(model_zip, **kwargs)
    objects = {**custom_objects(model_zip), **dict(kwargs.pop("custom_objects", None) or {})}
    return SAC.load(model_zip, custom_objects=objects, **kwargs)
