"""Which pickled weight files kvd loads without being told to: YOLOv8 weights load through
ultralytics with ``torch.load(weights_only=False)``, which runs whatever code the file holds.

Loaded without asking: the shipped weights (by content), and weights this machine's kvd wrote
(``kvd perception train-tip`` / ``finetune-tip`` register the SHA-256 of what they write in
:func:`registry_file`). Anything else needs ``kvd --trust-pickle ...`` (or
``KVD_TRUST_PICKLE=1``), so a file from elsewhere is loaded only when someone chose to.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

from kvd.atomic import write_json

#: Set to ``1`` to load pickled weights from anywhere (``kvd --trust-pickle`` sets it).
TRUST_ENV = "KVD_TRUST_PICKLE"
_SHIPPED = Path(__file__).resolve().parents[1] / "assets" / "models" / "tip_yolov8n.pt"


class UntrustedWeightsError(ValueError):
    """A pickled weights file neither shipped, nor written by this machine's kvd, nor trusted."""


def registry_file() -> Path:
    """Where the SHA-256 of the weights this machine's kvd wrote are kept."""
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "kvd" / "trusted_weights.json"


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def _shipped_digest() -> str:
    return sha256(_SHIPPED) if _SHIPPED.is_file() else ""


def _registered() -> set[str]:
    try:
        return set(json.loads(registry_file().read_text(encoding="utf-8")).get("sha256", []))
    except (OSError, ValueError, AttributeError):
        return set()


def register_trusted(path: str | Path) -> None:
    """Record that this machine's kvd wrote ``path`` (its SHA-256), so it loads without asking."""
    known = _registered() | {sha256(path)}
    write_json(registry_file(), {"sha256": sorted(known)}, indent=1)


def check_trusted(path: str | Path, what: str = "YOLOv8 tip weights") -> None:
    """Refuse to unpickle ``path`` unless it is shipped, written here, or trusted.

    Raises:
        UntrustedWeightsError: Says why and how to load it anyway.
    """
    if os.environ.get(TRUST_ENV) == "1":
        return
    digest = sha256(path)
    if digest == _shipped_digest() or digest in _registered():
        return
    raise UntrustedWeightsError(
        f"{path}: {what} load through ultralytics by unpickling (torch.load with "
        "weights_only=False), which runs whatever code the file holds. kvd loads without asking "
        f"only the shipped weights and weights this machine's kvd trained (listed in "
        f"{registry_file()}); for a file from elsewhere that you trust, run "
        f"`kvd --trust-pickle ...` (or set {TRUST_ENV}=1)"
    )
