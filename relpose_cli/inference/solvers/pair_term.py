"""A scorer plus an extra pairwise energy term: how solvers on synthetic energies see a prior.

The model-backed scorer takes its extra term at construction (`pipeline.build_scorer(...,
votes=term)`); `WithPairTerm` gives any other scorer (a `TableScorer` of synthetic energies in
tests) the same thing: the term is added to every score and to the tabulated energies the MST
and the mode proposals read. A term is an object with
`terms(ii (P,), jj (P,), R (Q | P×Q, 3, 3), blur=1.0) -> (P, Q)` energies (log-likelihood units).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import torch
from torch import Tensor

from relpose_cli.inference.scorer import Scorer
from relpose_cli.inference.solvers.base import score_pairs, table_of


class PairTerm(Protocol):
    """An energy term on ordered pairs (i, j) and candidate R_j_from_i."""

    def terms(self, ii: Tensor, jj: Tensor, R: Tensor, blur: float = 1.0) -> Tensor: ...


class WithPairTerm:
    """`base`'s energies plus `term`'s, for every pair and candidate (and on base's table)."""

    def __init__(self, base: Scorer, term: PairTerm) -> None:
        self.base, self.term, self.n = base, term, base.n
        table = table_of(base)
        if table is not None:
            grid, energies = table
            n = self.n
            pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
            ii = torch.tensor([p[0] for p in pairs])
            jj = torch.tensor([p[1] for p in pairs])
            extra = torch.zeros_like(energies)
            extra[ii, jj] = term.terms(ii, jj, grid).to(energies.dtype)
            self.grid, self.energies = grid, energies + extra

    def score(self, i: int, j: int, R_j_from_i: Tensor) -> Tensor:
        return self.score_pairs([(i, j)], R_j_from_i[None])[0]

    def score_pairs(self, pairs: Sequence[tuple[int, int]], R: Tensor) -> Tensor:
        """Energies (P, Q) of R (P, Q, 3, 3) for `pairs`: base plus term, in base's dtype."""
        ii = torch.tensor([p[0] for p in pairs], dtype=torch.long)
        jj = torch.tensor([p[1] for p in pairs], dtype=torch.long)
        e = score_pairs(self.base, pairs, R)
        return e + self.term.terms(ii, jj, R).to(e.dtype)
