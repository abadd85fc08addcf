"""Pairwise table and model-backed scorer: agree with the model, coarse-to-fine finds the peaks."""

from __future__ import annotations

import torch

from relpose_cli.eval.metrics import relative_rotation_errors
from relpose_cli.geometry.rotations import geodesic_distance, random_rotations
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference.options import SolveOptions
from relpose_cli.inference.pairwise import (
    GridTableScorer,
    ModelScorer,
    QuaternionIndex,
    compute_table,
    encode_images,
)
from relpose_cli.inference.pipeline import estimate_rotations, pairwise_accuracy


class FakeModel:
    """Same interface as RelPoseModel; an 'image' carries its true rotation in its first pixels.

    energies = κ (tr(Gᵀ R) - 3) around the true R_j_from_i = G, so solutions are checkable.
    """

    image_size = 8

    def __init__(self, kappa: float = 20.0) -> None:
        self.kappa = kappa
        self.calls = 0

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        return images[:, 0, 0, :9].double()  # (N, 9) flattened R_cam_from_world

    def energies(self, feat_i, feat_j, R):
        self.calls += 1
        Ri = feat_i.reshape(-1, 3, 3)
        Rj = feat_j.reshape(-1, 3, 3)
        G = Rj @ Ri.transpose(-1, -2)  # (P, 3, 3)
        Rd = R.double()
        if Rd.ndim == 3:
            Rd = Rd[None]
        return (self.kappa * ((G[:, None] * Rd).sum((-1, -2)) - 3.0)).float()


def fake_images(R: torch.Tensor) -> torch.Tensor:
    img = torch.zeros(R.shape[0], 3, 8, 9, dtype=torch.float64)
    img[:, 0, 0, :9] = R.reshape(-1, 9)
    return img


def test_table_matches_model_and_best_is_near_truth():
    R = random_rotations(4, torch.Generator().manual_seed(0), torch.float64)
    model = FakeModel()
    feats = encode_images(model, fake_images(R))
    grid = healpix_grid(2)
    table = compute_table(model, feats, level=2)
    assert table.energies.shape == (4, 4, 4608)
    assert table.evaluations == 12 * 4608
    assert torch.allclose(table.energies[1, 2], model.energies(feats[1:2], feats[2:3], grid)[0])
    assert (table.energies[torch.arange(4), torch.arange(4)] == 0).all()
    best = table.best_rotations()
    rel = R[None] @ R[:, None].transpose(-1, -2)  # rel[i, j] = R_j R_iᵀ
    off = ~torch.eye(4, dtype=torch.bool)
    assert torch.rad2deg(geodesic_distance(best, rel))[off].max() < 12.0  # within a level-2 cell


def test_coarse_to_fine_matches_full_grid_peaks():
    R = random_rotations(3, torch.Generator().manual_seed(1), torch.float64)
    model = FakeModel(kappa=30.0)
    feats = encode_images(model, fake_images(R))
    full = compute_table(model, feats, level=3)
    fast = compute_table(model, feats, level=3, coarse_level=1, top_cells=16)
    assert fast.evaluations < full.evaluations / 10
    assert torch.equal(fast.best()[0], full.best()[0])
    # Evaluated fine cells carry exact energies; the others inherit from coarser parents.
    i = full.best()[0][0, 1]
    assert torch.isclose(fast.energies[0, 1, i], full.energies[0, 1, i])


def test_model_scorer_agrees_with_energies_and_table_scorer():
    from relpose_cli.model.relpose import tiny_model

    model = tiny_model()
    images = torch.randn(3, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    feats = encode_images(model, images)
    grid = healpix_grid(1)
    table = compute_table(model, feats, level=1)
    scorer = ModelScorer(model, feats, table)
    R = random_rotations(7, torch.Generator().manual_seed(2))
    with torch.no_grad():
        ref = model.energies(feats[2:3], feats[0:1], R)[0]
        got = scorer.score(2, 0, R)
        assert torch.allclose(got.float(), ref, atol=1e-5)
        # On grid rotations the table scorer returns the same energies.
        ts = GridTableScorer(table.grid, table.energies)
        assert torch.allclose(ts.score(0, 1, grid[:5]), scorer.score(0, 1, grid[:5]).float(),
                              atol=1e-5)
        batch = scorer.score_pairs([(0, 1), (1, 2)], R[None].expand(2, -1, -1, -1))
        assert batch.shape == (2, 7)


def test_quaternion_index_is_the_exact_nearest_neighbour():
    grid = healpix_grid(1)
    R = random_rotations(500, torch.Generator().manual_seed(3))
    brute = (R.reshape(-1, 9) @ grid.reshape(-1, 9).T).argmax(-1)
    assert torch.equal(QuaternionIndex(grid).query(R), brute)


def test_pipeline_on_fake_model_recovers_truth():
    R = random_rotations(5, torch.Generator().manual_seed(4), torch.float64)
    model = FakeModel()
    for method in ("sequential", "mst", "coordinate-ascent", "gradient-ascent"):
        res = estimate_rotations(model, fake_images(R), SolveOptions(method=method, iterations=5))
        assert res.rotations.shape == (5, 3, 3)
        assert torch.allclose(res.rotations[0], torch.eye(3, dtype=torch.float64))
        acc = pairwise_accuracy(res.rotations, R)
        assert acc[15.0] == 1.0, method
    res = estimate_rotations(model, fake_images(R), SolveOptions(method="coordinate-ascent"))
    err = torch.as_tensor(relative_rotation_errors(res.rotations, R))
    assert err.max() < 2.0  # model-scored refinement goes well below the grid's cell size
