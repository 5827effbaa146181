"""FR-UNet (Liu et al. 2022): a full-resolution U-Net with feature aggregation and averaged outputs."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

# Four resolution levels: the input must be divisible by 2**(LEVELS - 1) (see `pad_to_multiple`).
LEVELS = 4
SIZE_MULTIPLE = 2 ** (LEVELS - 1)


@dataclass(frozen=True)
class FRUNetConfig:
    """Architecture of :class:`FRUNet`.

    Attributes:
        base_channels: Channels of the full-resolution branch; level k has base * 2**k. The
            published network uses 32 (64 / feature_scale 2).
        in_channels: Input image channels (1: mono camera).
        dropout: Dropout2d probability inside each residual conv block (0.2 published).
        fuse: Use the multi-dilation feature-aggregation block where channels change (as
            published) instead of a plain 1x1 conv.
        average_outputs: Average the five full-resolution heads (deep supervision outputs, as
            published) instead of using the last head only.
    """

    base_channels: int = 32
    in_channels: int = 1
    dropout: float = 0.2
    fuse: bool = True
    average_outputs: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.base_channels <= 256:
            raise ValueError(
                f"FRUNetConfig.base_channels must be in [1, 256], got {self.base_channels}"
            )
        if self.in_channels < 1:
            raise ValueError(f"FRUNetConfig.in_channels must be >= 1, got {self.in_channels}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"FRUNetConfig.dropout must be in [0, 1), got {self.dropout}")

    def to_dict(self) -> dict[str, object]:
        """Plain dict, stored in checkpoints so a weights file rebuilds its own network."""
        return asdict(self)


class _ResidualConv(nn.Module):
    """Two 3x3 conv-BN layers with dropout and an identity shortcut (FR-UNet's conv block)."""

    def __init__(self, channels: int, dropout: float) -> None:
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.Dropout2d(dropout),
            nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(channels, channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(channels),
            nn.Dropout2d(dropout),
        )
        self.act = nn.LeakyReLU(0.1, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.body(x) + x)


class _FeatureAggregation(nn.Module):
    """Sum of 1x1, 3x3 and dilated 3x3 convolutions, then BN: mixes receptive fields on fusion."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.c3 = nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False)
        self.c3d = nn.Conv2d(in_channels, out_channels, 3, padding=2, dilation=2, bias=False)
        self.norm = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(self.c1(x) + self.c3(x) + self.c3d(x))


class _Block(nn.Module):
    """One node of the FR-UNet grid: fuse the inputs, refine, and emit up/down-sampled copies.

    ``forward`` returns ``(same, up, down)``; ``up``/``down`` are None when the node has no
    coarser/finer neighbour in the next column.
    """

    def __init__(
        self,
        in_channels: int,
        channels: int,
        dropout: float,
        fuse: bool,
        up: bool = False,
        down: bool = False,
    ) -> None:
        super().__init__()
        self.merge: nn.Module
        if in_channels == channels:
            self.merge = nn.Identity()
        elif fuse:
            self.merge = _FeatureAggregation(in_channels, channels)
        else:
            self.merge = nn.Conv2d(in_channels, channels, 1)
        self.conv = _ResidualConv(channels, dropout)
        self.up = (
            nn.Sequential(
                nn.ConvTranspose2d(channels, channels // 2, 2, stride=2, bias=False),
                nn.BatchNorm2d(channels // 2),
                nn.LeakyReLU(0.1),
            )
            if up
            else None
        )
        self.down = (
            nn.Sequential(
                nn.Conv2d(channels, channels * 2, 2, stride=2, bias=False),
                nn.BatchNorm2d(channels * 2),
                nn.LeakyReLU(0.1, inplace=True),
            )
            if down
            else None
        )

    def forward(
        self, *inputs: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        x = inputs[0] if len(inputs) == 1 else torch.cat(inputs, dim=1)
        x = self.conv(self.merge(x))
        x_up = self.up(x) if self.up is not None else None
        x_down = self.down(x) if self.down is not None else None
        return x, x_up, x_down


class FRUNet(nn.Module):
    """FR-UNet with four resolution levels; returns logits (N, 1, H, W) for input (N, C, H, W).

    H and W must be multiples of 8 (use :func:`pad_to_multiple`). The node grid and the
    connections follow the published network (lseventeen/FR-UNet, ``fr_unet.py``): every
    column keeps a full-resolution path, each node takes its neighbours' up/down-sampled
    features, and the logits are the mean of five full-resolution 1x1 heads.
    """

    def __init__(self, config: FRUNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or FRUNetConfig()
        c1, c2, c3, c4 = (cfg.base_channels * 2**k for k in range(LEVELS))

        def blk(cin: int, c: int, up: bool = False, down: bool = False) -> _Block:
            return _Block(cin, c, cfg.dropout, cfg.fuse, up=up, down=down)

        # Level 1 (full resolution), columns left to right.
        self.l1 = nn.ModuleList(
            [
                blk(cfg.in_channels, c1, down=True),
                blk(c1, c1, down=True),
                blk(2 * c1, c1, down=True),
                blk(2 * c1, c1, down=True),
                blk(2 * c1, c1, down=True),
                blk(2 * c1, c1),
                blk(2 * c1, c1),
            ]
        )
        # Level 2 (1/2), starting one column in.
        self.l2 = nn.ModuleList(
            [
                blk(c2, c2, up=True, down=True),
                blk(2 * c2, c2, up=True, down=True),
                blk(3 * c2, c2, up=True, down=True),
                blk(3 * c2, c2, up=True),
                blk(3 * c2, c2, up=True),
            ]
        )
        # Level 3 (1/4) and level 4 (1/8).
        self.l3 = nn.ModuleList(
            [blk(c3, c3, up=True, down=True), blk(2 * c3, c3, up=True), blk(3 * c3, c3, up=True)]
        )
        self.l4 = blk(c4, c4, up=True)
        self.heads = nn.ModuleList([nn.Conv2d(c1, 1, 1) for _ in range(5)])
        self.apply(_init_he)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b, c = self.l1, self.l2, self.l3
        x1a, _, d1a = a[0](x)
        x1b, _, d1b = a[1](x1a)
        x2a, u2a, d2a = b[0](d1a)
        x1c, _, d1c = a[2](x1b, u2a)
        x2b, u2b, d2b = b[1](d1b, x2a)
        x3a, u3a, d3a = c[0](d2a)
        x1d, _, d1d = a[3](x1c, u2b)
        x2c, u2c, d2c = b[2](d1c, x2b, u3a)
        x3b, u3b, _ = c[1](d2b, x3a)
        _, u4, _ = self.l4(d3a)
        x1e, _, d1e = a[4](x1d, u2c)
        x2d, u2d, _ = b[3](d1d, x2c, u3b)
        _, u3c, _ = c[2](d2c, x3b, u4)
        x1f, _, _ = a[5](x1e, u2d)
        _, u2e, _ = b[4](d1e, x2d, u3c)
        x1g, _, _ = a[6](x1f, u2e)
        if not self.config.average_outputs:
            return self.heads[4](x1g)
        feats = (x1c, x1d, x1e, x1f, x1g)
        return torch.stack([h(f) for h, f in zip(self.heads, feats, strict=True)]).mean(dim=0)


def _init_he(module: nn.Module) -> None:
    # He (Kaiming) initialisation for the LeakyReLU(0.1) convs, as the published network does.
    if isinstance(module, nn.Conv2d | nn.ConvTranspose2d):
        nn.init.kaiming_normal_(module.weight, a=0.1)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.BatchNorm2d):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


def pad_to_multiple(
    x: torch.Tensor, multiple: int = SIZE_MULTIPLE
) -> tuple[torch.Tensor, tuple[int, int]]:
    """Reflect-pad the last two dims of ``x`` up to multiples of ``multiple``.

    Returns:
        The padded tensor and the original (height, width) to crop the output back to.
    """
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    if ph or pw:
        # Reflection needs the pad to be smaller than the side; replicate covers tiny inputs.
        mode = "reflect" if ph < h and pw < w else "replicate"
        x = nn.functional.pad(x, (0, pw, 0, ph), mode=mode)
    return x, (h, w)


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
