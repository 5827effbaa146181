"""The FR-UNet weights file: writing it (training, fine-tuning) and reading it (inference).

The lowest module of ``segmentation`` that touches weights, so that training and inference both
import it and neither imports the other at load time.
"""

from __future__ import annotations

from pathlib import Path

import torch

from kvd.atomic import check_zip, torch_save
from kvd.perception.segmentation.frunet import FRUNet, FRUNetConfig

WEIGHTS_FORMAT = "kvd-frunet"
WEIGHTS_VERSION = 1
DEFAULT_WEIGHTS = Path(__file__).resolve().parents[2] / "assets" / "models" / "frunet.pt"


def save_weights(
    model: FRUNet, path: str | Path, working_width_px: int, meta: dict | None = None
) -> Path:
    """Write the shipped-weights file: fp16 state dict + network config + working width."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {  # on the CPU: the file loads on any machine, whatever device trained it
        k: (v.detach().cpu().half() if v.is_floating_point() else v.detach().cpu())
        for k, v in model.state_dict().items()
    }
    payload = {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "model": model.config.to_dict(),
        "working_width_px": int(working_width_px),
        "state_dict": state,
        "meta": meta or {},
    }
    torch_save(payload, path)
    return path


def load_weights(path: str | Path, device: str = "cpu") -> tuple[FRUNet, dict]:
    """Rebuild the network stored in a weights file (see :func:`save_weights`).

    Returns:
        ``(model in eval mode, payload without the state dict)``.

    Raises:
        FileNotFoundError: The file does not exist (says how to make one).
        ValueError: The file is not a kvd FR-UNet weights file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"FR-UNet weights not found at {path}; train them with "
            f"`kvd perception train-seg --out DIR` and pass DIR/frunet.pt"
        )
    check_zip(path, "FR-UNet weights file")  # torch.load does not check the zip's CRCs
    payload = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
        raise ValueError(f"{path} is not a kvd FR-UNet weights file")
    model = FRUNet(FRUNetConfig(**payload["model"]))
    state = {k: v.float() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
    model.load_state_dict(state)
    # channels_last: ~20% faster convolutions on this CPU (measured, base 16 at 616x512).
    model.to(device).to(memory_format=torch.channels_last).eval()
    info = {k: v for k, v in payload.items() if k != "state_dict"}
    return model, info
