"""Local descriptors at stride 8, and their contrastive loss on ground-truth correspondences.

The backbone's 5 x 5 map (stride 32) is too coarse to say where a patch of one view went in
another. `hypercolumn` taps EfficientNet-Lite0 at strides 8, 16 and 32 (blocks 4, 10, 15) and
stacks them at stride 8 (20 x 20 cells of a 160-px crop); `DescriptorHead` maps that to unit
descriptors. `info_nce` trains them on dense labels from renders
(`relpose_cli.synthetic.correspondences`): each visible cell of view i must pick, among all cells
of view j, the one its surface point lands in.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

TAPS = (4, 10, 15)  # EfficientNet-Lite0 blocks ending at strides 8, 16, 32
TAP_CHANNELS = 40 + 112 + 320
STRIDE = 8


def taps(backbone, images: Tensor) -> list[Tensor]:
    """(B, 3, S, S) images -> the maps after blocks TAPS (strides 8, 16, 32)."""
    x = backbone.stem(images)
    maps = []
    for k, block in enumerate(backbone.blocks):
        x = block(x)
        if k in TAPS:
            maps.append(x)
        if k == TAPS[-1]:
            break
    return maps


def stack_taps(maps: list[Tensor]) -> Tensor:
    """The tapped maps, upsampled to the first one's size (stride 8) and stacked on channels."""
    size = maps[0].shape[-2:]
    return torch.cat([maps[0]] + [F.interpolate(m, size=size, mode="bilinear",
                                                align_corners=False) for m in maps[1:]], 1)


def hypercolumn(backbone, images: Tensor) -> Tensor:
    """(B, 3, S, S) images -> (B, 472, S/8, S/8): the tapped maps upsampled to stride 8."""
    return stack_taps(taps(backbone, images))


class DescriptorHead(nn.Module):
    """Hypercolumn (B, C, h, w) -> unit descriptors (B, dim, h, w); a light 1-3-1 conv stack."""

    def __init__(self, in_channels: int = TAP_CHANNELS, hidden: int = 128, dim: int = 64):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 1), nn.GELU(),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.GELU(),
            nn.Conv2d(hidden, dim, 1),
        )
        self.log_scale = nn.Parameter(torch.tensor(2.5))  # learned inverse temperature, log

    def forward(self, x: Tensor) -> Tensor:
        return F.normalize(self.net(x), dim=1)


def cell_targets(pixels_i: Tensor, pixels_j: Tensor, visible: Tensor, cells: int,
                 stride: int = STRIDE) -> tuple[Tensor, Tensor]:
    """Ground-truth matches in cell indices: (source cell of i, target cell of j), visible only.

    pixels_*: (M, 2) pixel coordinates (u, v) in the crops; cells: cells per side.
    """
    def index(p: Tensor) -> Tensor:
        c = (p / stride).floor().long().clamp(0, cells - 1)
        return c[:, 1] * cells + c[:, 0]

    return index(pixels_i[visible]), index(pixels_j[visible])


def info_nce(desc_i: Tensor, desc_j: Tensor, src: Tensor, dst: Tensor, scale: Tensor) -> Tensor:
    """Contrastive loss of one pair: cell src[k] of i against every cell of j, target dst[k].

    desc_*: (dim, h, w) unit descriptors; src, dst: (K,) flat cell indices; scale: the
    inverse temperature. Symmetric (i -> j and j -> i).
    """
    a, b = desc_i.flatten(1), desc_j.flatten(1)  # (dim, n)
    logits = scale * (a[:, src].T @ b)  # (K, n)
    back = scale * (b[:, dst].T @ a)
    return 0.5 * (F.cross_entropy(logits, dst) + F.cross_entropy(back, src))


def match_accuracy(desc_i: Tensor, desc_j: Tensor, src: Tensor, dst: Tensor, cells: int,
                   tolerance: int = 1) -> Tensor:
    """(K,) bool: the best-matching cell of j for each src cell is within `tolerance` cells
    (Chebyshev distance) of the true one."""
    a, b = desc_i.flatten(1), desc_j.flatten(1)
    best = (a[:, src].T @ b).argmax(1)
    dr = (best // cells - dst // cells).abs()
    dc = (best % cells - dst % cells).abs()
    return torch.maximum(dr, dc) <= tolerance
