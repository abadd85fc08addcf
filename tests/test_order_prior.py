"""The order prior on synthetic energies with known answers (no network)."""

from __future__ import annotations

import math

import pytest
import torch

from relpose_cli.errors import RelposeError
from relpose_cli.eval.metrics import relative_rotation_errors
from relpose_cli.geometry.rotations import axis_angle_to_matrix, random_rotations
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference.order_prior import OrderPrior, solve_ordered
from relpose_cli.inference.pairwise import GridTableScorer
from relpose_cli.inference.solvers import coordinate_ascent, mst
from relpose_cli.inference.solvers.base import joint_score
from relpose_cli.inference.solvers.pair_term import WithPairTerm


def about_up(deg: float) -> torch.Tensor:
    """A turn of `deg` degrees about the camera's y axis (the upright camera's vertical)."""
    return axis_angle_to_matrix(torch.tensor([0.0, math.radians(deg), 0.0], dtype=torch.float64))


def path(azimuths: list[float]) -> torch.Tensor:
    """Cameras (N, 3, 3) turned about their common vertical axis by `azimuths` degrees."""
    return torch.stack([about_up(a) for a in azimuths])


def peak(grid: torch.Tensor, target: torch.Tensor, kappa: float = 8.0) -> torch.Tensor:
    """κ(tr(targetᵀ g) - 3) over the grid: an energy peaked at `target`."""
    return kappa * ((target * grid.double()).sum((-1, -2)) - 3.0)


def mixture_table(grid, R_true, R_alt, cameras: set[int], lead: float, flat: set = frozenset()):
    """(N, N, G) energies: each pair peaked at the truth; pairs touching `cameras` also peaked,
    `lead` higher, at the alternative R_alt's relative rotation; pairs in `flat` are 0."""
    n = R_true.shape[0]
    E = torch.zeros(n, n, grid.shape[0], dtype=torch.float64)
    for i in range(n):
        for j in range(n):
            if i == j or (i, j) in flat or (j, i) in flat:
                continue
            true = peak(grid, R_true[j] @ R_true[i].T)
            if i in cameras or j in cameras:
                alt = peak(grid, R_alt[j] @ R_alt[i].T) + lead
                E[i, j] = torch.logaddexp(true, alt)
            else:
                E[i, j] = true
    return E.float()


def solve(scorer) -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    return coordinate_ascent(scorer, mst(scorer).rotations, gen).rotations


def max_error(R, R_ref) -> float:
    return float(relative_rotation_errors(R, R_ref).max())


@pytest.fixture(scope="module")
def grid() -> torch.Tensor:
    return healpix_grid(2)  # 4,608 rotations, ~15° cells


def test_terms_bounded_windowed_and_symmetric():
    prior = OrderPrior((3.0, 1.0), turn_weight=2.0)
    R = random_rotations(64, torch.Generator().manual_seed(0), torch.float64)
    ii = torch.tensor([0, 1, 0, 2, 0, 3])
    jj = torch.tensor([1, 0, 2, 0, 3, 0])
    e = prior.terms(ii, jj, R).double()
    assert e.shape == (6, 64) and e.dtype == torch.float64
    assert (e <= 0).all() and (e[:2] >= -5.0).all() and (e[2:4] >= -1.0).all()
    assert (e[4:] == 0).all()  # list distance 3: outside the window
    # the near term depends on the angle only: R for (i, j) and Rᵀ for (j, i) cost the same
    near = OrderPrior((3.0,))
    fwd = near.terms(torch.tensor([0]), torch.tensor([1]), R)
    bwd = near.terms(torch.tensor([1]), torch.tensor([0]), R.transpose(-1, -2))
    assert torch.allclose(fwd, bwd)
    # sin²(θ/2): 0 at the identity, the full weight at a half turn
    half = about_up(180.0)[None]
    assert float(near.terms(torch.tensor([0]), torch.tensor([1]), half)) == pytest.approx(-3.0)
    assert float(near.terms(torch.tensor([0]), torch.tensor([1]), torch.eye(3)[None])) == 0.0


def test_turn_term_penalises_steps_against_the_direction_of_travel():
    prior = OrderPrior((0.0,), turn_weight=2.0)
    step = about_up(40.0)[None]
    with_, against = (float(prior.with_turn(t).terms(torch.tensor([0]), torch.tensor([1]), step))
                      for t in (1, -1))
    assert max(with_, against) > -0.1 and min(with_, against) < -1.9
    # the same step read backwards, (1, 0) with R_0_from_1 = stepᵀ, agrees on the direction
    back = float(prior.with_turn(1).terms(torch.tensor([1]), torch.tensor([0]),
                                          step.transpose(-1, -2)))
    assert back == pytest.approx(with_, abs=1e-6)
    # only list neighbours
    assert float(prior.terms(torch.tensor([0]), torch.tensor([2]), step)) == 0.0


def test_bad_settings_are_one_line_errors():
    with pytest.raises(RelposeError):
        OrderPrior((-1.0,))
    with pytest.raises(RelposeError):
        OrderPrior((1.0,), turn=0)


def test_zero_term_leaves_the_scorer_unchanged(grid):
    R = path([0, 30, 60, 90])
    E = mixture_table(grid, R, R, set(), 0.0)
    base = GridTableScorer(grid, E)
    wrapped = WithPairTerm(base, OrderPrior((0.0,)))
    assert torch.equal(wrapped.energies, base.energies)
    assert torch.equal(solve(wrapped), solve(base))


def test_prior_resolves_a_front_back_flip(grid):
    """Camera 2 seen from its back: every pair touching it prefers the flipped camera by 0.5.
    Without the prior the solve takes the flip; with it, the neighbours' nearness wins."""
    truth = path([0, 30, 60, 90, 120])
    flipped = path([0, 30, 240, 90, 120])
    scorer = GridTableScorer(grid, mixture_table(grid, truth, flipped, {2}, lead=0.5))
    plain = solve(scorer)
    assert max_error(plain, flipped) < 15 and max_error(plain, truth) > 90
    ordered = solve(WithPairTerm(scorer, OrderPrior((3.0,))))
    assert max_error(ordered, truth) < 15


def test_prior_does_not_override_a_strong_disagreement(grid):
    """The same flip, preferred by 5 per pair: far more than the bounded prior can pay."""
    truth = path([0, 30, 60, 90, 120])
    flipped = path([0, 30, 240, 90, 120])
    scorer = GridTableScorer(grid, mixture_table(grid, truth, flipped, {2}, lead=5.0))
    ordered = solve(WithPairTerm(scorer, OrderPrior((3.0,), turn_weight=1.0)))
    assert max_error(ordered, flipped) < 15


def test_turn_term_resolves_a_mirrored_step(grid):
    """Pair (1, 2) cannot tell +40° from -40° (and leans to the wrong one); pair (0, 2) says
    nothing (so camera 2 is held by one pair only: within a grid cell, errors < 30°, against
    80° between the answers). The turn term, given the direction by pair (0, 1), picks the
    consistent step, and `solve_ordered` finds that direction itself."""
    truth = path([0, 40, 80])
    mirrored = path([0, 40, 0])
    E = mixture_table(grid, truth, mirrored, {2}, lead=0.3, flat={(0, 2)})
    scorer = GridTableScorer(grid, E)
    assert max_error(solve(scorer), mirrored) < 30
    near_only = solve(WithPairTerm(scorer, OrderPrior((2.0,))))
    assert max_error(near_only, mirrored) < 30  # same angle either way: nearness cannot tell
    prior = OrderPrior((2.0,), turn_weight=2.0)

    def score(sc, R):
        return float(joint_score(sc, R))

    res, used = solve_ordered(prior, lambda p: WithPairTerm(scorer, p),
                              lambda sc: coordinate_ascent(sc, mst(sc).rotations,
                                                           torch.Generator().manual_seed(0)),
                              score)
    assert max_error(res.rotations, truth) < 30
    other = WithPairTerm(scorer, used.with_turn(-used.turn))
    assert score(WithPairTerm(scorer, used), res.rotations) > score(other, solve(other))


def test_turn_consistency_costs_only_reversals_and_its_conditional_matches_total():
    from relpose_cli.inference.order_prior import TurnConsistency

    term = TurnConsistency(2.0)
    steady = path([0, 40, 80, 120])
    assert term.total(steady) == pytest.approx(term.total(path([0, -40, -80, -120])), abs=1e-9)
    assert term.total(steady) > -0.01  # no reversal: (almost) free either way round
    assert term.total(path([0, 40, 0, 40])) < -3.9  # two reversals, 2 each
    # conditional(R, k, C) is total() with R_k = C, up to terms without camera k
    R = random_rotations(5, torch.Generator().manual_seed(3), torch.float64)
    C = random_rotations(7, torch.Generator().manual_seed(4), torch.float64)
    for k in range(5):
        cond = term.conditional(R, k, C)
        totals = []
        for c in C:
            Rk = R.clone()
            Rk[k] = c
            totals.append(term.total(Rk))
        totals = torch.tensor(totals, dtype=torch.float64)
        assert torch.allclose(cond - cond[0], totals - totals[0], atol=1e-9)


def test_turn_consistency_in_coordinate_ascent_resolves_a_mirrored_step(grid):
    """The mirrored step of the test above, resolved by the triple form without a guessed
    direction; with no triple term, coordinate ascent is unchanged bit for bit."""
    from relpose_cli.inference.order_prior import TurnConsistency

    truth = path([0, 40, 80])
    mirrored = path([0, 40, 0])
    scorer = GridTableScorer(grid, mixture_table(grid, truth, mirrored, {2}, lead=0.3,
                                                 flat={(0, 2)}))
    init = mst(scorer).rotations
    plain = coordinate_ascent(scorer, init, torch.Generator().manual_seed(0))
    again = coordinate_ascent(scorer, init, torch.Generator().manual_seed(0), triple=None)
    assert torch.equal(plain.rotations, again.rotations) and plain.history == again.history
    assert max_error(plain.rotations, mirrored) < 30
    ordered = coordinate_ascent(scorer, init, torch.Generator().manual_seed(0),
                                triple=TurnConsistency(2.0))
    assert max_error(ordered.rotations, truth) < 30


def test_paths_come_in_order_and_draws_are_sorted():
    import numpy as np

    from relpose_cli.inference.order_prior import signed_turn
    from relpose_cli.synthetic.trajectories import TRAJECTORIES, path_rotations, sample_indices

    for kind in TRAJECTORIES:
        R = torch.as_tensor(path_rotations(kind, 20, np.random.default_rng(5)))
        steps = R[1:] @ R[:-1].transpose(-1, -2)
        turns = signed_turn(steps)
        if kind == "sweep":  # out, back, out: the turn changes sign twice
            assert int((torch.sign(turns[1:]) != torch.sign(turns[:-1])).sum()) == 2
        else:  # one way round, every step
            assert (torch.sign(turns) == torch.sign(turns[0])).all()
        if kind == "turntable":
            assert torch.allclose(turns, turns[0].expand_as(turns), atol=1e-9)
    rng = np.random.default_rng(0)
    assert sample_indices(20, 5, "uniform", rng).tolist() == [0, 5, 10, 14, 19]
    draw = sample_indices(20, 10, "random", rng)
    assert len(set(draw.tolist())) == 10 and (np.diff(draw) > 0).all()
    with pytest.raises(RelposeError):
        sample_indices(20, 21, "random", rng)
