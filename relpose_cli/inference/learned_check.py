"""The learned model's check on a reconstruction's cameras, before hybrid v2 keeps them fixed.

For two registered cameras a and b, the model scores the reconstruction's relative rotation
R_b R_aᵀ as a log density against the uniform density on SO(3): its energy there minus the log
of the mean of exp(energy) over the pairwise table's equal-volume grid (an estimate of the
partition function), averaged over both directions of the pair. A wrong camera (a face of a box
registered by a homography, a view flipped onto the other side) is typically tens of nats below
chance where the model has learned the object. Right edges mostly stay near or above chance,
but not always: on CO3D backpack frames, where the model is confidently wrong, some reached
-7 (bench/learned_check.py, RESULTS.md). So one edge is not enough: an edge below CONTRADICTED
contradicts the geometry, and only a camera contradicted by more than half of the other kept
cameras is dropped, the most contradicted first; the learned solve places it like an
unregistered one.

Edges the model cannot judge (a view of a box turned by 180°, which the model's own pairwise
distribution allows too) pass. A check on the whole solution was tried and dropped: falling
back to the learned solve when the kept cameras score far below the learned joint solution
fixed validation renders, but on real photos where the model is confidently wrong (CO3D
backpack frames that COLMAP gets right) it threw the right geometry away (RESULTS.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from relpose_cli.inference.solvers.base import score_pairs

CONTRADICTED = -5.0  # nats below the uniform density: the model contradicts the edge


def log_density_ratios(scorer, rotations: Mapping[int, Tensor]) -> tuple[list[int], Tensor]:
    """(cameras, (K, K) float64) of the model's log density ratio of every pair's relative
    rotation, symmetric, diagonal 0. scorer: a ModelScorer with its table (`energies`)."""
    keys = sorted(rotations)
    k = len(keys)
    out = torch.zeros(k, k, dtype=torch.float64)
    if k < 2:
        return keys, out
    E = scorer.energies
    log_z = torch.logsumexp(E.double(), -1) - math.log(E.shape[-1])  # (N, N)
    pairs = [(keys[a], keys[b]) for a in range(k) for b in range(k) if a != b]
    R = torch.stack([torch.as_tensor(rotations[j], dtype=torch.float64)
                     @ torch.as_tensor(rotations[i], dtype=torch.float64).T for i, j in pairs])
    with torch.no_grad():
        energy = score_pairs(scorer, pairs, R[:, None])[:, 0]
    index = {c: a for a, c in enumerate(keys)}
    for (i, j), e in zip(pairs, energy.tolist(), strict=True):
        out[index[i], index[j]] += 0.5 * (e - float(log_z[i, j]))
    return keys, out + out.T


def contradicted_cameras(scorer, rotations: Mapping[int, Tensor],
                         candidates: Sequence[int] | None = None) -> list[int]:
    """The cameras of `rotations` ({index: R_cam_from_world}) the model contradicts (see the
    module docstring), in the order they were dropped. candidates: the only cameras that may be
    dropped (all when None); the others still vote."""
    keys, ratio = log_density_ratios(scorer, rotations)
    against = ratio < CONTRADICTED
    alive = list(range(len(keys)))
    allowed = set(keys if candidates is None else candidates)
    dropped: list[int] = []
    while len(alive) > 1:
        sub = against[alive][:, alive].double()
        share = sub.sum(1) / (len(alive) - 1)
        open_ = [a for a in range(len(alive)) if keys[alive[a]] in allowed]
        if not open_:
            break
        worst = max(open_,
                    key=lambda a: (float(share[a]), -float(ratio[alive[a], alive].sum())))
        if float(share[worst]) <= 0.5:
            break
        dropped.append(keys[alive.pop(worst)])
    return dropped

