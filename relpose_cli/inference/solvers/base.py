"""What every solver shares: the result type, batched pair scoring, joint and conditional scores.

Solvers see the model only through a `Scorer` (relpose_cli.inference.scorer). A scorer may offer
`score_pairs(pairs, R (P, Q, 3, 3)) -> (P, Q)` to score many pairs in one call (one batched MLP call
for a model-backed scorer); `score_pairs` here falls back to a loop over `score` otherwise.
Rotations are R_cam_from_world (N, 3, 3); the relative rotation of pair (i, j) is R_j @ R_i.T.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from relpose_cli.geometry.rotations import quaternion_to_matrix
from relpose_cli.geometry.so3_grid import super_fibonacci
from relpose_cli.inference.scorer import Scorer
from relpose_cli.inference.solvers.modes import best_cells

Pair = tuple[int, int]
ProgressFn = Callable[[int, int], None]  # (done, total) -> None


@dataclass
class SolverResult:
    """rotations (N, 3, 3) float64 R_cam_from_world; history: joint score after each step."""

    rotations: Tensor
    history: list[float]
    confidence: Tensor  # (N,) in [0, 1]
    info: dict = field(default_factory=dict)


def all_pairs(n: int) -> list[Pair]:
    """The N(N-1) ordered pairs (i, j), i != j."""
    return [(i, j) for i in range(n) for j in range(n) if i != j]


def score_pairs(scorer: Scorer, pairs: Sequence[Pair], R: Tensor) -> Tensor:
    """Energies (P, Q) of candidate relative rotations R (P, Q, 3, 3) for `pairs` (P)."""
    batched = getattr(scorer, "score_pairs", None)
    if batched is not None:
        return batched(list(pairs), R)
    return torch.stack([scorer.score(i, j, R[p]) for p, (i, j) in enumerate(pairs)])


def relative(R: Tensor, pairs: Sequence[Pair]) -> Tensor:
    """Relative rotations R_j @ R_i.T (P, 3, 3) of `pairs` for cameras R (N, 3, 3)."""
    i = torch.tensor([p[0] for p in pairs], dtype=torch.long)
    j = torch.tensor([p[1] for p in pairs], dtype=torch.long)
    return R[j] @ R[i].transpose(-1, -2)


def joint_score(scorer: Scorer, R: Tensor, cameras: Sequence[int] | None = None) -> Tensor:
    """Σ over ordered pairs of f(R_j @ R_i.T, I_i, I_j) for R (N, 3, 3); a 0-d tensor.

    With `cameras`, only pairs among those cameras count (used when some images have no camera).
    """
    idx = list(range(R.shape[0])) if cameras is None else list(cameras)
    pairs = [(i, j) for i in idx for j in idx if i != j]
    if not pairs:
        return torch.zeros((), dtype=torch.float64)
    return score_pairs(scorer, pairs, relative(R, pairs)[:, None]).sum().double()


def conditional_scores(
    scorer: Scorer,
    R: Tensor,
    k: int,
    candidates: Tensor,
    partners: Sequence[int],
    chunk: int = 16384,
) -> Tensor:
    """Σ_{i in partners} f(C R_iᵀ, I_i, I_k) + f(R_i Cᵀ, I_k, I_i) for candidates C (Q, 3, 3).

    Returns (Q,) float64.

    This is the part of the joint score that depends on camera k (the paper's eq. 4).
    """
    partners = [i for i in partners if i != k]
    out = torch.zeros(candidates.shape[0], dtype=torch.float64)
    if not partners:
        return out
    Ri = R[partners].to(candidates.dtype)  # (M, 3, 3)
    pairs = [(i, k) for i in partners] + [(k, i) for i in partners]
    for s in range(0, candidates.shape[0], chunk):
        C = candidates[s : s + chunk]
        fwd = C[None] @ Ri.transpose(-1, -2)[:, None]  # (M, q, 3, 3): R_k_from_i
        bwd = Ri[:, None] @ C.transpose(-1, -2)[None]  # (M, q, 3, 3): R_i_from_k
        e = score_pairs(scorer, pairs, torch.cat([fwd, bwd], 0))
        out[s : s + chunk] = e.sum(0).double()
    return out


def table_of(scorer: Scorer) -> tuple[Tensor, Tensor] | None:
    """(grid (G, 3, 3), energies (N, N, G)) when the scorer carries a pairwise table, else None."""
    grid = getattr(scorer, "grid", None)
    energies = getattr(scorer, "energies", None)
    if isinstance(grid, Tensor) and isinstance(energies, Tensor):
        return grid, energies
    return None


def tabulate(scorer: Scorer, size: int = 4608) -> tuple[Tensor, Tensor]:
    """A pairwise table from the scorer: its own, or scored on `size` super-Fibonacci rotations."""
    table = table_of(scorer)
    if table is not None:
        return table
    grid = super_fibonacci(size, dtype=torch.float64)
    pairs = all_pairs(scorer.n)
    e = score_pairs(scorer, pairs, grid[None].expand(len(pairs), -1, -1, -1))
    energies = torch.zeros(scorer.n, scorer.n, size, dtype=e.dtype)
    for p, (i, j) in enumerate(pairs):
        energies[i, j] = e[p]
    return grid, energies


def best_relative(scorer: Scorer) -> tuple[Tensor, Tensor]:
    """Each ordered pair's best relative rotation (N, N, 3, 3) float64 and its probability (N, N).
    """
    grid, energies = tabulate(scorer)
    index, prob = best_cells(energies)
    return grid.double()[index], prob


def camera_confidence(scorer: Scorer, R: Tensor, threshold_deg: float = 15.0) -> Tensor:
    """Per-camera agreement of the solution with the pairwise distributions, (N,) in [0, 1].

    For each ordered pair (i, j) this is the probability mass the pair's distribution puts within
    `threshold_deg` of the solved R_j @ R_i.T; a camera's confidence is the mean over its 2(N-1)
    pairs. 1 = every pair is sure of this camera, low = its pairs disagree or are ambiguous.
    """
    n = R.shape[0]
    if n < 2:
        return torch.ones(n, dtype=torch.float64)
    grid, energies = tabulate(scorer)
    cos_thr = math.cos(math.radians(threshold_deg))
    flat = grid.reshape(-1, 9).double()
    mass = torch.zeros(n, n, dtype=torch.float64)
    for i in range(n):
        rel = (R @ R[i].T).reshape(n, 9).double()  # (N, 9): R_j_from_i for every j
        cos = (rel @ flat.T - 1.0) / 2.0  # (N, G) cos of the angle to each grid rotation
        prob = torch.softmax(energies[i].double(), -1)
        mass[i] = (prob * (cos >= cos_thr)).sum(-1)
    mass.fill_diagonal_(0.0)
    return ((mass.sum(0) + mass.sum(1)) / (2 * (n - 1))).clamp(0.0, 1.0)


def perturb(R: Tensor, sigma: float, n: int, generator: torch.Generator | None) -> Tensor:
    """n small random rotations about R (3, 3): exp(ω) R with ω ~ N(0, σ²) per axis -> (n, 3, 3)."""
    w = torch.randn(n, 3, generator=generator, dtype=torch.float64) * sigma
    return small_rotation(w).to(R.dtype) @ R


def small_rotation(w: Tensor) -> Tensor:
    """Rotation vectors (..., 3) -> (..., 3, 3) via the quaternion (1, ω/2) (smooth at 0)."""
    return quaternion_to_matrix(torch.cat([torch.ones_like(w[..., :1]), w / 2], -1))


def regauge(R: Tensor, anchor: int = 0) -> Tensor:
    """Rotate the world so camera `anchor` is I: R_i <- R_i R_anchorᵀ (relative rotations kept)."""
    R = orthonormalise(R)
    out = R @ R[anchor].T
    out[anchor] = torch.eye(3, dtype=R.dtype)
    return out


def orthonormalise(R: Tensor) -> Tensor:
    """Nearest rotations (..., 3, 3) (SVD), removing float32 round-off of grid rotations."""
    U, _, Vh = torch.linalg.svd(R)
    d = torch.det(U @ Vh)
    U = torch.cat([U[..., :2], U[..., 2:] * d[..., None, None]], -1)
    return U @ Vh
