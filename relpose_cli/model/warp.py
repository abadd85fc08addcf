"""Sphere-proxy warp: where each cell of image i's feature map lands in image j under a rotation.

Object-centred cameras look at the object's centre, and the crop frames the object. Modelling
the object as a sphere filling the crop (orthographic, normalised crop coordinates in [-1, 1],
OpenCV axes: x right, y down, z forward), the front-surface point seen through cell m of image i
is X = (x, y, -sqrt(r² - x² - y²)); under the relative rotation R_j_from_i it moves to R·X, which
image j sees at (x', y') when it still faces that camera (z' < 0). The warp score of a rotation
is the mean feature similarity between each cell and the place it lands, a geometric energy term
that rewards rotations consistent with where image content went, and that the MLP would
otherwise have to learn from data.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import Tensor

RADIUS = 0.95  # sphere radius in crop units: the crop is the object's box x ~1.15


def cell_centres(size: int) -> Tensor:
    """Centres of a size x size grid of cells in normalised crop coordinates: (size², 2) (x, y)."""
    c = (torch.arange(size, dtype=torch.float32) * 2 + 1) / size - 1
    yy, xx = torch.meshgrid(c, c, indexing="ij")
    return torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)


@functools.lru_cache(maxsize=8)
def _sources(size: int, radius: float) -> tuple[Tensor, Tensor]:
    """Front-surface points (M, 3) of the cells on the sphere, and those cells' indices (M,)."""
    xy = cell_centres(size)
    r2 = radius**2 - (xy**2).sum(-1)
    on = r2 > 0
    return torch.cat([xy[on], -r2[on].sqrt()[:, None]], -1), torch.nonzero(on)[:, 0]


_TAPS = torch.tensor([[0, 0], [1, 0], [0, 1], [1, 1]])  # bilinear neighbours as (dx, dy)


def warp_matrix(R: Tensor, size: int, radius: float = RADIUS) -> Tensor:
    """Rotations (..., 3, 3) -> bilinear warp weights (..., size², size²) from cells of i to j.

    Row m holds where cell m of image i lands among the cells of image j, scaled by how squarely
    the point still faces camera j; rows of cells off the sphere, or turned away, are zero. Rows
    are divided by the number of cells on the sphere, so a score is a mean similarity.
    """
    n = size * size
    src, rows = _sources(size, radius)
    src, rows, taps = src.to(R), rows.to(R.device), _TAPS.to(R.device)
    X = torch.einsum("...ab,mb->...ma", R, src)  # (..., M, 3)
    facing = (-X[..., 2] / radius).clamp(min=0)
    g = (X[..., :2] + 1) * (size / 2) - 0.5  # continuous cell coordinates (col, row)
    g0 = g.floor()
    frac = (g - g0)[..., None, :]  # (..., M, 1, 2)
    c = g0.long()[..., None, :] + taps  # (..., M, 4, 2) neighbour cells
    w = torch.where(taps.bool(), frac, 1 - frac).prod(-1)  # (..., M, 4)
    inside = ((c >= 0) & (c < size)).all(-1)
    w = w * inside * (facing / len(src))[..., None]
    col = c[..., 1].clamp(0, size - 1) * size + c[..., 0].clamp(0, size - 1)
    flat = (rows[:, None] * n + col).flatten(-2)  # (..., 4M) positions in the flat (n, n) matrix
    W = R.new_zeros(R.shape[:-2] + (n * n,)).scatter_add(-1, flat, w.flatten(-2))
    return W.reshape(R.shape[:-2] + (n, n))


def warp_scores(corr: Tensor, R: Tensor, size: int, radius: float = RADIUS) -> Tensor:
    """Warp scores (P, Q) of per-pair rotations R (P, Q, 3, 3) for flattened correlations corr
    (P, size⁴): Σ corr · warp_matrix(R) without building the mostly-zero (size², size²)
    matrices. Row m of a pair's correlation is a size x size map over image j's cells;
    `grid_sample` reads it bilinearly where cell m lands, with the same cell-centre convention
    and zeros outside (the solvers' hot path; equal up to float rounding, ~30x faster)."""
    src, rows = _sources(size, radius)
    P, Q, M = R.shape[0], R.shape[1], len(src)
    X = R @ src.to(R).T  # (P, Q, 3, M)
    facing = (-X[..., 2, :] / radius).clamp(min=0) / M
    maps = corr.reshape(P, size * size, size, size)[:, rows.to(corr.device)]  # (P, M, s, s)
    where = X[..., :2, :].permute(0, 3, 1, 2).reshape(P * M, Q, 1, 2)  # (x, y) in [-1, 1]
    read = F.grid_sample(maps.reshape(P * M, 1, size, size), where, mode="bilinear",
                         padding_mode="zeros", align_corners=False)
    return (read.reshape(P, M, Q).transpose(1, 2) * facing).sum(-1)
