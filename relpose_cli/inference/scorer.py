"""Scorers: what solvers see of the pairwise model.

A scorer answers "how likely is relative rotation R_j_from_i for the ordered image pair (i, j)?"
as an energy (log-probability up to a per-pair constant). Solvers take a scorer, never an
nn.Module, so they can be tested on synthetic energies with known answers.
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor


class Scorer(Protocol):
    """Energies of candidate relative rotations for ordered image pairs."""

    n: int  # number of images

    def score(self, i: int, j: int, R_j_from_i: Tensor) -> Tensor:
        """(Q, 3, 3) candidate R_j_from_i (OpenCV, R_j @ R_i.T) -> (Q,) energies of pair (i, j)."""
        ...


class PairTerm(Protocol):
    """An energy added to the model's for every ordered pair (a prior, or another cue).

    `terms(ii, jj, R, blur)`: energies (P, Q) float32 of pairs (ii[p], jj[p]) (P,) under
    R_j_from_i, R (Q, 3, 3) shared by every pair or (P, Q, 3, 3). blur > 1 asks for a term
    widened to a coarse grid's spacing (blur x the finest), where the nearest cell is far off.
    """

    def terms(self, ii: Tensor, jj: Tensor, R: Tensor, blur: float = 1.0) -> Tensor: ...


class TableScorer:
    """Scorer backed by energies tabulated on a shared rotation set.

    `grid` (G, 3, 3) holds candidate relative rotations; `energies` (N, N, G) holds the energy of
    grid[g] as R_j_from_i for pair (i, j) (the diagonal is unused). Arbitrary rotations are scored
    by their nearest grid rotation (largest trace of gridᵀR); solvers that propose grid rotations
    can use `score_index` and skip the lookup.
    """

    def __init__(self, grid: Tensor, energies: Tensor) -> None:
        if grid.ndim != 3 or grid.shape[1:] != (3, 3):
            raise ValueError(f"grid must be (G, 3, 3), got {tuple(grid.shape)}")
        n = energies.shape[0]
        if energies.shape != (n, n, grid.shape[0]):
            raise ValueError(
                f"energies must be (N, N, {grid.shape[0]}), got {tuple(energies.shape)}"
            )
        self.grid = grid
        self.energies = energies
        self.n = n

    def nearest(self, R: Tensor) -> Tensor:
        """(Q, 3, 3) -> (Q,) index of the nearest grid rotation."""
        flat_grid = self.grid.reshape(-1, 9).to(R.dtype)
        return (R.reshape(-1, 9) @ flat_grid.T).argmax(-1)

    def score_index(self, i: int, j: int, index: Tensor) -> Tensor:
        """Energies of grid entries `index` (Q,) for pair (i, j)."""
        return self.energies[i, j, index]

    def score(self, i: int, j: int, R_j_from_i: Tensor) -> Tensor:
        return self.score_index(i, j, self.nearest(R_j_from_i))


def log_softmax_table(energies: Tensor) -> Tensor:
    """Normalise tabulated energies (..., G) into log-probabilities over the grid."""
    return torch.log_softmax(energies, dim=-1)
