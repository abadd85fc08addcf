"""Block coordinate ascent on the joint score (the paper's algorithm 2), faithful and fast.

Each step replaces one camera's rotation by the best of a set of candidates under the terms of
the joint score that involve it; the current rotation is always a candidate, so the joint score
never decreases.

faithful=True is the paper: `iterations` (200) steps, each on a random camera, with `samples`
(250,000) Haar-uniform candidates. The fast path instead proposes, for camera k, the rotations its
pairs point to (R_k = M R_i for the top grid modes M of pair (i, k), and likewise from (k, i)),
plus optional uniform samples, then refines the winner coarse-to-fine with small random
perturbations; it sweeps over all cameras until a sweep stops improving (at most `iterations`
sweeps). Both re-gauge at the end so camera 0 is the identity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from relpose_cli.geometry.so3_grid import uniform_samples
from relpose_cli.inference.scorer import Scorer
from relpose_cli.inference.solvers.base import (
    ProgressFn,
    SolverResult,
    camera_confidence,
    conditional_scores,
    joint_score,
    perturb,
    regauge,
    table_of,
)
from relpose_cli.inference.solvers.modes import top_modes

FAITHFUL_ITERATIONS = 200
FAITHFUL_SAMPLES = 250_000
FAST_SWEEPS = 10
# Sweeps stop when they gain less than this per camera (log-probability units). Past the first
# sweeps the gains are sub-degree local moves: on 100 held-out test renders (N = 5 and 8) a
# tolerance of 0.05 instead of 0.001 cut the solver's time by 45% at equal accuracy.
SWEEP_TOL = 0.05
LOCAL_SCALES_DEG = (6.0, 2.0, 0.7)


def mode_rotations(scorer: Scorer, num_modes: int) -> Tensor | None:
    """Top-mode relative rotations (N, N, m, 3, 3) float64 of the scorer's table, or None."""
    table = table_of(scorer)
    if table is None:
        return None
    grid, energies = table
    return grid.double()[top_modes(energies, grid, num_modes)]


def propose(R: Tensor, k: int, partners: Sequence[int], modes: Tensor | None) -> Tensor:
    """Candidates (Q, 3, 3) for camera k from its pairs' modes, given partners' rotations R."""
    if modes is None or not partners:
        return R.new_zeros(0, 3, 3)
    p = torch.tensor(list(partners), dtype=torch.long)
    Ri = R[p][:, None]  # (M, 1, 3, 3)
    fwd = modes[p, k] @ Ri  # R_k = R_k_from_i R_i
    bwd = modes[k, p].transpose(-1, -2) @ Ri  # R_k = (R_i_from_k)ᵀ R_i
    return torch.cat([fwd, bwd], 0).reshape(-1, 3, 3)


def update_camera(
    scorer: Scorer,
    R: Tensor,
    k: int,
    partners: Sequence[int],
    candidates: Tensor,
    generator: torch.Generator | None,
    local_scales_deg: Sequence[float] = LOCAL_SCALES_DEG,
    local_samples: int = 32,
) -> tuple[Tensor, float, float]:
    """Best rotation of camera k among R[k] and `candidates`, refined locally.

    Returns (new R_k (3, 3), conditional score of the old R_k, conditional score of the new one).
    """
    cands = torch.cat([R[k][None], candidates.to(R.dtype)], 0)
    scores = conditional_scores(scorer, R, k, cands, partners)
    old = float(scores[0])
    best_i = int(scores.argmax())
    best, best_score = cands[best_i], float(scores[best_i])
    for scale in local_scales_deg:
        moves = perturb(best, math.radians(scale), local_samples, generator)
        local = torch.cat([best[None], moves])
        s = conditional_scores(scorer, R, k, local, partners)
        i = int(s.argmax())
        if i > 0 and float(s[i]) > best_score:
            best, best_score = local[i], float(s[i])
    return best, old, best_score


@torch.no_grad()
def coordinate_ascent(
    scorer: Scorer,
    init: Tensor | None = None,
    generator: torch.Generator | None = None,
    *,
    faithful: bool = False,
    iterations: int | None = None,
    samples: int | None = None,
    num_modes: int = 4,
    local_scales_deg: Sequence[float] = LOCAL_SCALES_DEG,
    local_samples: int = 32,
    free: Sequence[int] | None = None,
    tol: float = SWEEP_TOL,
    keep: int = 8,
    progress: ProgressFn | None = None,
) -> SolverResult:
    """Coordinate ascent from `init` (N, 3, 3) (default: the MST solution).

    `free` limits which cameras may move (the others stay exactly as given and no re-gauging is
    done: used for registering new views). `samples`: uniform candidates per step (faithful
    default 250,000; fast default 0). `iterations`: steps (faithful, default 200) or maximum
    sweeps (fast, default 10). Sweeps stop when one gains less than `tol` per camera.
    """
    n = scorer.n
    if init is None:
        from relpose_cli.inference.solvers.mst import mst

        init = mst(scorer).rotations
    R = init.double().clone()
    movable = list(range(n)) if free is None else sorted(set(free))
    score = float(joint_score(scorer, R))
    history = [score]
    steps = 0
    if faithful:
        iters = FAITHFUL_ITERATIONS if iterations is None else iterations
        q = FAITHFUL_SAMPLES if samples is None else samples
        for t in range(iters):
            k = movable[int(torch.randint(len(movable), (1,), generator=generator))]
            cands = uniform_samples(q, generator, dtype=torch.float64)
            others = [i for i in range(n) if i != k]
            R[k], old, new = update_camera(scorer, R, k, others, cands, generator, (), 0)
            score += new - old
            history.append(score)
            steps += 1
            if progress is not None:
                progress(t + 1, iters)
    else:
        sweeps = FAST_SWEEPS if iterations is None else iterations
        q = 0 if samples is None else samples
        modes = mode_rotations(scorer, num_modes)
        coarse = getattr(scorer, "coarse", None)
        if coarse is not None and coarse is not scorer:
            # Stage 1: settle the discrete choice of modes on the cheap table scorer.
            staged = coordinate_ascent(
                coarse, R, generator, iterations=sweeps, samples=q, num_modes=num_modes,
                local_scales_deg=(), free=free, tol=tol,
            ).rotations
            staged_score = float(joint_score(scorer, staged))
            if staged_score > score:  # keep the guarantee under the exact scorer
                R, score = staged, staged_score
                history.append(score)
        for sweep in range(sweeps):
            start = score
            order = torch.randperm(len(movable), generator=generator).tolist()
            for idx in order:
                k = movable[idx]
                others = [i for i in range(n) if i != k]
                cands = propose(R, k, others, modes)
                if q:
                    cands = torch.cat([cands, uniform_samples(q, generator, dtype=torch.float64)])
                if coarse is not None and coarse is not scorer and len(cands) > keep:
                    pre = conditional_scores(coarse, R, k, cands, others)
                    cands = cands[pre.topk(keep).indices]
                R[k], old, new = update_camera(
                    scorer, R, k, others, cands, generator, local_scales_deg, local_samples
                )
                score += new - old
                history.append(score)
                steps += 1
            if progress is not None:
                progress(sweep + 1, sweeps)
            if score - start < tol * len(movable):
                if progress is not None:
                    progress(sweeps, sweeps)
                break
    if free is None:
        R = regauge(R)
    info = {
        "method": "coordinate-ascent",
        "faithful": faithful,
        "steps": steps,
        "samples": q,
    }
    return SolverResult(R, history, camera_confidence(scorer, R), info)
