"""Gradient ascent on the joint energy with Adam, from the MST solution (the paper's ablation).

Each camera k ≠ 0 is R_k = exp(ω_k) R_k⁰ with a free rotation vector ω_k; Adam maximises the joint
score. The scorer must be differentiable in its rotations (a model-backed scorer): a table scorer
is piecewise constant, so it is refused. The best iterate is returned, so the result never scores
below the start.
"""

from __future__ import annotations

import torch
from torch import Tensor

from relpose_cli.errors import RelposeError
from relpose_cli.inference.scorer import Scorer
from relpose_cli.inference.solvers.base import (
    ProgressFn,
    SolverResult,
    all_pairs,
    camera_confidence,
    relative,
    score_pairs,
    small_rotation,
)


def _joint(scorer: Scorer, R: Tensor) -> Tensor:
    pairs = all_pairs(scorer.n)
    return score_pairs(scorer, pairs, relative(R, pairs)[:, None]).sum()


def gradient_ascent(
    scorer: Scorer,
    init: Tensor | None = None,
    *,
    iterations: int = 200,
    lr: float = 0.01,
    progress: ProgressFn | None = None,
) -> SolverResult:
    """Adam on the joint energy from `init` (N, 3, 3) (default: MST); camera 0 stays fixed."""
    n = scorer.n
    if init is None:
        from relpose_cli.inference.solvers.mst import mst

        init = mst(scorer).rotations
    R0 = init.double().detach()
    w = torch.zeros(n - 1, 3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([w], lr=lr)
    best_R, best_score, history = R0.clone(), None, []
    with torch.enable_grad():
        for t in range(iterations + 1):
            R = torch.cat([R0[:1], small_rotation(w) @ R0[1:]], 0)
            score = _joint(scorer, R)
            if t == 0 and not score.requires_grad:
                raise RelposeError(
                    "gradient-ascent needs a differentiable, model-backed scorer "
                    "(a tabulated scorer is piecewise constant)"
                )
            value = float(score.detach())
            if best_score is None or value > best_score:
                best_score, best_R = value, R.detach().clone()
            history.append(best_score)
            if t == iterations:
                break
            opt.zero_grad()
            (-score).backward()
            opt.step()
            if progress is not None:
                progress(t + 1, iterations)
    conf = camera_confidence(scorer, best_R)
    info = {"method": "gradient-ascent", "iterations": iterations, "lr": lr}
    return SolverResult(best_R, history, conf, info)
