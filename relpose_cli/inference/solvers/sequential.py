"""Sequential chain: cameras linked in file order by each consecutive pair's best rotation."""

from __future__ import annotations

import torch

from relpose_cli.inference.scorer import Scorer
from relpose_cli.inference.solvers.base import (
    SolverResult,
    best_relative,
    camera_confidence,
    joint_score,
)


@torch.no_grad()
def sequential(scorer: Scorer) -> SolverResult:
    """R_0 = I, R_k = R*_{k from k-1} @ R_{k-1} (the paper's sequential baseline)."""
    best, _ = best_relative(scorer)
    R = torch.eye(3, dtype=torch.float64).repeat(scorer.n, 1, 1)
    for k in range(1, scorer.n):
        R[k] = best[k - 1, k] @ R[k - 1]
    score = float(joint_score(scorer, R))
    return SolverResult(R, [score], camera_confidence(scorer, R), {"method": "sequential"})
