"""The learned model's veto on a reconstruction's cameras (inference/learned_check.py), on a
synthetic scorer whose energy peaks at known relative rotations."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from relpose_cli.geometry.rotations import random_rotations
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference import learned_check as lc
from relpose_cli.inference import pipeline as pl
from relpose_cli.inference.colmap_engine import Reconstruction
from relpose_cli.inference.options import SolveOptions

TRUTH = random_rotations(5, torch.Generator().manual_seed(11), torch.float64)


class PeakedScorer:
    """energy(i, j, R) = kappa · (cos of R's angle to the true R_j R_iᵀ − 1), with its table on
    the level-1 grid, like a ModelScorer (kappa 0: a model that knows nothing)."""

    def __init__(self, kappa: float) -> None:
        self.kappa = kappa
        self.grid = healpix_grid(1, torch.float64)
        n = len(TRUTH)
        self.energies = torch.zeros(n, n, len(self.grid), dtype=torch.float64)
        for i in range(n):
            for j in range(n):
                if i != j:
                    self.energies[i, j] = self._energy(i, j, self.grid)

    def _energy(self, i: int, j: int, R: torch.Tensor) -> torch.Tensor:
        true = TRUTH[j] @ TRUTH[i].T
        cos = ((true.T @ R).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
        return self.kappa * (cos - 1)

    def score_pairs(self, pairs, R):
        return torch.stack([self._energy(i, j, R[p]) for p, (i, j) in enumerate(pairs)])


def _turned(R: torch.Tensor, degrees: float) -> torch.Tensor:
    a = math.radians(degrees)
    about_y = torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0],
                            [-math.sin(a), 0, math.cos(a)]], dtype=torch.float64)
    return about_y @ R


def test_ratios_are_symmetric_and_match_the_definition():
    scorer = PeakedScorer(20.0)
    cams = {k: TRUTH[k] for k in (0, 2, 3)}
    keys, ratio = lc.log_density_ratios(scorer, cams)
    assert keys == [0, 2, 3] and torch.allclose(ratio, ratio.T)
    log_z = torch.logsumexp(scorer.energies[0, 2], 0) - math.log(len(scorer.grid))
    # at the true relative rotation the energy is 0 in both directions
    assert ratio[0, 1].item() == pytest.approx(-0.5 * (log_z + torch.logsumexp(
        scorer.energies[2, 0], 0) - math.log(len(scorer.grid))).item())
    assert ratio[0, 1] > 5 and ratio.diagonal().abs().max() == 0


def test_a_wrong_camera_is_dropped_and_right_ones_are_kept():
    scorer = PeakedScorer(20.0)
    right = {k: TRUTH[k] for k in range(5)}
    assert lc.contradicted_cameras(scorer, right) == []
    wrong = dict(right)
    wrong[3] = _turned(TRUTH[3], 120.0)  # e.g. a box face registered by a homography
    assert lc.contradicted_cameras(scorer, wrong) == [3]


def test_only_candidates_are_dropped_and_the_others_still_vote():
    scorer = PeakedScorer(20.0)
    wrong = {k: TRUTH[k] for k in range(5)}
    wrong[3] = _turned(TRUTH[3], 120.0)
    assert lc.contradicted_cameras(scorer, wrong, candidates=[0, 1]) == []
    assert lc.contradicted_cameras(scorer, wrong, candidates=[3]) == [3]


def test_the_check_never_drops_a_well_supported_camera(monkeypatch):
    """A model whose log density ratios vote against camera 3 on every edge: with camera 3
    well supported it stays, with it weak it is placed again."""
    from relpose_cli.model.relpose import tiny_model

    def against_3(scorer, rotations):
        keys = sorted(rotations)
        ratio = torch.full((len(keys), len(keys)), 2.0, dtype=torch.float64)
        ratio[keys.index(3)] = ratio[:, keys.index(3)] = -40.0
        return keys, ratio.fill_diagonal_(0.0)

    monkeypatch.setattr(lc, "log_density_ratios", against_3)
    model = tiny_model(32).eval()
    images = torch.randn(5, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    cams = {k: TRUTH[k].numpy() for k in range(5)}
    opts = SolveOptions(grid_level=2, coarse_level=1, top_cells=8, check=True)
    with torch.no_grad():
        kept = pl.colmap_hybrid_rotations(model, images, Reconstruction(cams, 500.0, weak=[1]),
                                          opts)
        placed = pl.colmap_hybrid_rotations(model, images,
                                            Reconstruction(cams, 500.0, weak=[1, 3]), opts)
    assert kept.settings["colmap_contradicted"] == [] and kept.settings["new"] == []
    assert placed.settings["colmap_contradicted"] == [3] and placed.settings["new"] == [3]


def test_a_model_that_knows_nothing_vetoes_nothing():
    scorer = PeakedScorer(0.0)
    cams = {k: _turned(TRUTH[k], 40.0 * k) for k in range(5)}
    _, ratio = lc.log_density_ratios(scorer, cams)
    assert ratio.abs().max() < 1e-9
    assert lc.contradicted_cameras(scorer, cams) == []


def test_two_cameras_against_each_other_lose_one():
    scorer = PeakedScorer(20.0)
    cams = {0: TRUTH[0], 1: _turned(TRUTH[1], 150.0)}
    assert len(lc.contradicted_cameras(scorer, cams)) == 1


def test_the_hybrid_places_contradicted_cameras_like_unregistered_ones(monkeypatch):
    from relpose_cli.model.relpose import tiny_model

    model = tiny_model(32).eval()
    images = torch.randn(4, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    recon = Reconstruction({k: TRUTH[k].numpy() for k in range(4)}, 500.0, weak=[2])
    monkeypatch.setattr(lc, "contradicted_cameras", lambda scorer, cams, weak: [2])
    table = SolveOptions(grid_level=2, coarse_level=1, top_cells=8, check=True)
    with torch.no_grad():
        res = pl.colmap_hybrid_rotations(model, images, recon, table)
        unchecked = pl.colmap_hybrid_rotations(model, images, recon, replace(table, check=False))
    assert res.settings["colmap_contradicted"] == [2] and res.settings["new"] == [2]
    assert unchecked.settings["colmap_contradicted"] == [] and unchecked.settings["new"] == []

