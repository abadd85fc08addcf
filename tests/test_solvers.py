"""Solvers on synthetic energies with known answers (no network)."""

from __future__ import annotations

import math

import pytest
import torch

from relpose_cli.errors import RelposeError
from relpose_cli.eval.metrics import accuracy, relative_rotation_errors
from relpose_cli.geometry.rotations import axis_angle_to_matrix, random_rotations
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference.pairwise import GridTableScorer
from relpose_cli.inference.solvers import (
    coordinate_ascent,
    gradient_ascent,
    mst,
    register,
    sequential,
)
from relpose_cli.inference.solvers.base import camera_confidence, joint_score
from relpose_cli.inference.solvers.modes import top_modes


def trace_energy(R: torch.Tensor, target: torch.Tensor, kappa: float) -> torch.Tensor:
    """κ(tr(targetᵀR) - 3) = 2κ(cos θ - 1) ≈ -κθ²: smooth, peaked at target."""
    return kappa * ((target * R).sum((-1, -2)) - 3.0)


class AnalyticScorer:
    """Continuous scorer: f(R, I_i, I_j) = κ_ij (tr(Gᵀ R) - 3) around the true R_j_from_i = G."""

    def __init__(self, R_gt: torch.Tensor, kappa: torch.Tensor | float = 20.0) -> None:
        self.R_gt = R_gt.double()
        self.n = R_gt.shape[0]
        full = torch.full((self.n, self.n), float(kappa))
        self.kappa = kappa if torch.is_tensor(kappa) else full

    def score(self, i: int, j: int, R_j_from_i: torch.Tensor) -> torch.Tensor:
        target = self.R_gt[j] @ self.R_gt[i].T
        return trace_energy(R_j_from_i.double(), target, float(self.kappa[i, j]))


def synthetic_table(
    R_gt: torch.Tensor, grid: torch.Tensor, kappa: torch.Tensor, noise: float, seed: int = 0
) -> torch.Tensor:
    """(N, N, G) energies: κ_ij (tr(Gᵀ g) - 3) around each pair's truth, plus Gaussian noise."""
    n = R_gt.shape[0]
    gen = torch.Generator().manual_seed(seed)
    g = grid.double()
    E = torch.zeros(n, n, grid.shape[0], dtype=torch.float64)
    for i in range(n):
        for j in range(n):
            if i != j:
                E[i, j] = trace_energy(g, R_gt[j] @ R_gt[i].T, float(kappa[i, j]))
    E += noise * torch.randn(E.shape, generator=gen, dtype=torch.float64)
    return E.float()


def errors(R: torch.Tensor, R_gt: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(relative_rotation_errors(R, R_gt))


@pytest.fixture(scope="module")
def grid() -> torch.Tensor:
    return healpix_grid(2)  # 4,608 rotations, ~15° cells


def gt(n: int, seed: int = 1) -> torch.Tensor:
    R = random_rotations(n, torch.Generator().manual_seed(seed), torch.float64)
    return R @ R[0].T  # camera 0 = I, like the solvers' gauge


def test_chain_and_tree_recover_clean_truth(grid):
    R_gt = gt(6)
    scorer = GridTableScorer(grid, synthetic_table(R_gt, grid, torch.full((6, 6), 8.0), 0.05))
    for solver in (sequential, mst):
        res = solver(scorer)
        assert torch.allclose(res.rotations[0], torch.eye(3, dtype=torch.float64))
        assert errors(res.rotations, R_gt).max() < 25.0  # a few grid cells of accumulated error
        assert res.confidence.shape == (6,)
        assert ((res.confidence >= 0) & (res.confidence <= 1)).all()


def test_mst_uses_the_confident_edges(grid):
    """Pair (0, 2) is sharp and others are noisy: the tree must use it, not the chain 0-1-2."""
    R_gt = gt(3)
    kappa = torch.full((3, 3), 1.0)
    kappa[0, 2] = kappa[2, 0] = 40.0
    kappa[1, 2] = kappa[2, 1] = 40.0
    scorer = GridTableScorer(grid, synthetic_table(R_gt, grid, kappa, 0.0))
    res = mst(scorer)
    assert sorted(tuple(sorted(e)) for e in res.info["edges"]) == [(0, 2), (1, 2)]


def flipped_table(grid: torch.Tensor):
    """Pair (0, 1) has a sharper, slightly higher peak at a 180°-flipped relative rotation.

    Every other pair (i, 1) is broader but agrees with the truth, so the MST takes the wrong
    mode for camera 1 and coordinate ascent must switch it back.
    """
    n = 6
    R_gt = gt(n, seed=3)
    kappa = torch.full((n, n), 3.0)
    kappa[0, :] = kappa[:, 0] = 12.0  # 0 is the hub: every camera but 1 hangs off it correctly
    g = grid.double()
    E = synthetic_table(R_gt, grid, kappa, 0.02, seed=5).double()
    flip = axis_angle_to_matrix(torch.tensor([0.0, math.pi, 0.0], dtype=torch.float64))
    for i, j in ((0, 1), (1, 0)):
        true_rel = R_gt[j] @ R_gt[i].T
        wrong = flip @ true_rel
        E[i, j] = torch.maximum(
            trace_energy(g, true_rel, 40.0), trace_energy(g, wrong, 40.0) + 1.0
        )
    return R_gt, GridTableScorer(grid, E.float())


def test_coordinate_ascent_recovers_from_a_wrong_mst_mode(grid):
    R_gt, scorer = flipped_table(grid)
    init = mst(scorer)
    err_init = errors(init.rotations, R_gt).reshape(6, 5)
    assert err_init[1].min() > 150.0  # camera 1 took the flipped mode
    res = coordinate_ascent(scorer, init.rotations, torch.Generator().manual_seed(0))
    err = errors(res.rotations, R_gt)
    assert err.max() < 20.0
    assert res.history[-1] > res.history[0]
    assert torch.allclose(res.rotations[0], torch.eye(3, dtype=torch.float64))


def test_faithful_coordinate_ascent_also_recovers(grid):
    R_gt, scorer = flipped_table(grid)
    init = mst(scorer).rotations
    res = coordinate_ascent(
        scorer, init, torch.Generator().manual_seed(0), faithful=True, iterations=30, samples=1000
    )
    assert accuracy(relative_rotation_errors(res.rotations, R_gt), 30.0) == 1.0
    assert len(res.history) == 31


@pytest.mark.parametrize("faithful", [False, True])
def test_history_never_decreases(grid, faithful):
    R_gt = gt(5, seed=7)
    kappa = torch.full((5, 5), 2.0)
    scorer = GridTableScorer(grid, synthetic_table(R_gt, grid, kappa, 1.0, seed=2))
    init = random_rotations(5, torch.Generator().manual_seed(9), torch.float64)
    res = coordinate_ascent(
        scorer, init, torch.Generator().manual_seed(1), faithful=faithful, iterations=20,
        samples=500,
    )
    h = torch.tensor(res.history)
    assert (h[1:] >= h[:-1] - 1e-9).all()
    # The bookkept history matches a recomputation of the joint score (re-gauging keeps it).
    assert math.isclose(float(joint_score(scorer, res.rotations)), res.history[-1], rel_tol=1e-5)


def test_fast_path_with_continuous_scorer_is_precise():
    """With an exact (continuous) scorer, local refinement drives errors well below a cell."""
    R_gt = gt(5, seed=11)
    scorer = AnalyticScorer(R_gt)
    start = R_gt @ axis_angle_to_matrix(torch.tensor([0.2, -0.1, 0.15], dtype=torch.float64))
    start[0] = R_gt[0]
    res = coordinate_ascent(scorer, start, torch.Generator().manual_seed(0), iterations=15)
    assert errors(res.rotations, R_gt).max() < 2.0


def test_gradient_ascent_improves_and_refuses_tables(grid):
    R_gt = gt(4, seed=13)
    scorer = AnalyticScorer(R_gt)
    noise = axis_angle_to_matrix(
        0.1 * torch.randn(4, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    )
    init = noise @ R_gt
    res = gradient_ascent(scorer, init, iterations=150, lr=0.02)
    assert res.history[-1] > res.history[0]
    assert errors(res.rotations, R_gt).max() < errors(init, R_gt).max()
    table = GridTableScorer(grid, synthetic_table(R_gt, grid, torch.full((4, 4), 5.0), 0.0))
    with pytest.raises(RelposeError, match="differentiable"):
        gradient_ascent(table, init, iterations=2)


def test_register_keeps_fixed_cameras(grid):
    R_gt = gt(5, seed=17)
    scorer = GridTableScorer(grid, synthetic_table(R_gt, grid, torch.full((5, 5), 8.0), 0.05))
    # The fixed cameras come in another gauge; new cameras must follow that gauge.
    G = random_rotations(1, torch.Generator().manual_seed(4), torch.float64)[0]
    fixed = {i: R_gt[i] @ G for i in (0, 2, 3)}
    R = register(scorer, fixed, [1, 4], torch.Generator().manual_seed(0), samples=500)
    for i, Ri in fixed.items():
        assert torch.equal(R[i], Ri)
    assert errors(R, R_gt @ G).max() < 20.0
    with pytest.raises(RelposeError):
        register(scorer, {}, [0, 1, 2, 3, 4])
    with pytest.raises(RelposeError):
        register(scorer, fixed, [1])  # image 4 is neither fixed nor new


def test_confidence_high_for_truth_low_for_wrong(grid):
    R_gt = gt(4, seed=19)
    scorer = GridTableScorer(grid, synthetic_table(R_gt, grid, torch.full((4, 4), 100.0), 0.0))
    good = camera_confidence(scorer, R_gt)
    bad = camera_confidence(scorer, random_rotations(4, torch.Generator().manual_seed(1)).double())
    assert good.min() > 0.9
    assert bad.max() < 0.2


def test_top_modes_are_separated(grid):
    R_gt = gt(2, seed=23)
    E = synthetic_table(R_gt, grid, torch.full((2, 2), 10.0), 0.0)
    idx = top_modes(E, grid, m=3, min_separation_deg=30.0)
    assert idx.shape == (2, 2, 3)
    R = grid.double()[idx[0, 1]]
    ang = torch.rad2deg(torch.acos((((R[:, None] * R[None]).sum((-1, -2)) - 1) / 2).clamp(-1, 1)))
    assert (ang[~torch.eye(3, dtype=torch.bool)] >= 30.0).all()
    assert idx[0, 1, 0] == E[0, 1].argmax()
