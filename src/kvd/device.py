"""Where torch work runs: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``, checked with one-line errors.

Every command that runs a network (``kvd train``, ``eval``, ``run``, ``demo``, ``reproduce``
and the perception trainers) takes ``--device``; the library functions take ``device=`` with
a resolved torch device string. CPU is the default (and what the test suite covers); ``auto``
takes the first GPU when torch sees one.
"""

from __future__ import annotations

import re

DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"
_SPEC = re.compile(r"^(auto|cpu|cuda(?::(\d+))?)$")


class DeviceError(ValueError):
    """A device that is malformed or not present on this machine (one line, for the CLI)."""


def check_device_spec(spec: str) -> str:
    """``spec`` lower-cased if it is ``auto``, ``cpu``, ``cuda`` or ``cuda:N``; nothing is
    checked against the hardware (a Ray driver without a GPU checks what its workers get).

    Raises:
        DeviceError: Any other text.
    """
    text = str(spec).strip().lower()
    if not _SPEC.match(text):
        raise DeviceError(f"device must be {DEVICE_CHOICES}, got {spec!r}")
    return text


def _no_gpu_reason(torch: object) -> str:
    cuda = getattr(getattr(torch, "version", None), "cuda", None)
    version = getattr(torch, "__version__", "?")
    if cuda is None:
        return f"this torch {version} is a CPU-only build"
    return (
        f"torch {version} (built for CUDA {cuda}) finds no GPU: no NVIDIA driver, or "
        "CUDA_VISIBLE_DEVICES hides them"
    )


def resolve_device(spec: str = "cpu") -> str:
    """The torch device string for ``spec``: ``"cpu"`` or ``"cuda:N"``.

    ``auto`` is ``cuda:0`` when torch sees a GPU, else ``cpu``; ``cuda`` is ``cuda:0``.

    Raises:
        DeviceError: A malformed spec, ``cuda`` on a machine where torch sees no GPU, or
            ``cuda:N`` beyond the GPUs torch sees. The message is one line.
    """
    text = check_device_spec(spec)
    if text == "cpu":
        return "cpu"  # no torch import: ``kvd --help`` and CPU runs stay light
    import torch

    available = torch.cuda.is_available()
    if text == "auto":
        return "cuda:0" if available else "cpu"
    if not available:
        raise DeviceError(f"device {text!r}: {_no_gpu_reason(torch)}; use --device cpu")
    m = _SPEC.match(text)
    index = int(m.group(2)) if m and m.group(2) is not None else 0
    count = torch.cuda.device_count()
    if index >= count:
        raise DeviceError(
            f"device {text!r}: torch sees {count} GPU{'s' * (count != 1)} "
            f"(cuda:0..cuda:{count - 1})"
        )
    return f"cuda:{index}"
