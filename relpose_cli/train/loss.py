"""The training loss: negative log-likelihood over an SO(3) grid with the ground truth inserted."""

from __future__ import annotations

import torch
from torch import Tensor

from relpose_cli.geometry.rotations import random_rotations


def candidate_rotations(
    R_gt: Tensor, grid: Tensor, k: int, generator: torch.Generator | None = None
) -> Tensor:
    """Per-example candidate sets (P, K, 3, 3) whose entry 0 is the ground truth.

    The equivolumetric `grid` (G, 3, 3) is rigidly rotated per example by R_gt @ grid[0]ᵀ, which
    maps grid[0] onto R_gt and keeps the set uniform; K-1 further entries are drawn uniformly
    from the rest (with replacement: sorting G random keys per example costs more than the MLP;
    all of them, in order, when k >= G).
    """
    P, G = R_gt.shape[0], grid.shape[0]
    if k >= G:
        idx = torch.arange(G).expand(P, G)
    else:
        rest = torch.randint(1, G, (P, k - 1), generator=generator)
        idx = torch.cat([torch.zeros(P, 1, dtype=torch.long), rest], -1)
    align = R_gt @ grid[0].T.to(R_gt)  # (P, 3, 3)
    return align[:, None] @ grid.to(R_gt)[idx]


def shared_negatives(grid: Tensor, k: int, generator: torch.Generator | None = None) -> Tensor:
    """k rotations (k, 3, 3) drawn uniformly, shared by every pair of a batch.

    A random rigid rotation of random grid entries is uniform on SO(3), like the per-example
    sets of `candidate_rotations`; sharing them lets the warp term and the rotation half of the
    head run once per batch instead of once per pair. Each pair's ground truth goes in front.
    """
    idx = torch.randint(0, grid.shape[0], (k,), generator=generator)
    spin = random_rotations(1, generator, grid.dtype)[0]
    return spin.to(grid) @ grid[idx]


def nll_loss(energies: Tensor) -> Tensor:
    """Energies (P, K) with the ground truth in column 0 -> mean of -log softmax(energies)[:, 0]."""
    return -torch.log_softmax(energies, dim=-1)[:, 0].mean()
