"""Top modes of tabulated pair distributions: the candidate relative rotations fast solvers try."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def top_modes(
    energies: Tensor, grid: Tensor, m: int = 4, min_separation_deg: float = 30.0
) -> Tensor:
    """Indices (..., m) of the m best grid rotations of each distribution, pairwise ≥ min_sep apart.

    energies (..., G) on grid (G, 3, 3). Greedy non-maximum suppression over the top 16·m entries;
    when fewer than m separated modes exist, the remaining slots repeat the best one.
    """
    shape = energies.shape[:-1]
    flat = energies.reshape(-1, energies.shape[-1])
    k = min(16 * m, flat.shape[-1])
    top = flat.topk(k, dim=-1).indices  # (B, K), best first
    R = grid.reshape(-1, 9).double()[top]  # (B, K, 9)
    cos = (R @ R.transpose(-1, -2) - 1.0) / 2.0  # (B, K, K) cos of pairwise angles
    near = cos > math.cos(math.radians(min_separation_deg))
    alive = torch.ones(top.shape, dtype=torch.bool)
    chosen = []
    rows = torch.arange(top.shape[0])
    for _ in range(m):
        # First alive entry of each row (entries are sorted by energy); fall back to the best.
        has = alive.any(-1)
        first = torch.where(has, alive.float().argmax(-1), torch.zeros_like(has, dtype=torch.long))
        chosen.append(top[rows, first])
        alive &= ~near[rows, first]
    return torch.stack(chosen, -1).reshape(shape + (m,))


def best_cells(energies: Tensor) -> tuple[Tensor, Tensor]:
    """Each pair's best grid index (N, N) and its probability (N, N) float64, diagonal 0, of an
    (N, N, G) table, a row at a time (the whole table in float64 was 5.8 GB at N = 100)."""
    n = energies.shape[0]
    prob = torch.empty(energies.shape[:-1], dtype=torch.float64)
    index = torch.empty(energies.shape[:-1], dtype=torch.long)
    for i in range(n):
        prob[i], index[i] = torch.softmax(energies[i].double(), -1).max(-1)
    return index, prob.masked_fill(torch.eye(n, dtype=torch.bool), 0.0)
