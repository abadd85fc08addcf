"""A prior for ordered captures: list neighbours are near in rotation; the path turns one way.

Frames of a video, or photos numbered as they were taken walking around an object, come in the
order of the camera's path. `OrderPrior` turns that into a pairwise energy term (the joint solve's
`votes=` hook: it enters the pairwise table the MST reads and every score of coordinate ascent)
for the pairs whose list positions differ by d = 1..len(weights):

- **near**: -w_d · sin²(θ/2), θ the candidate's rotation angle: 0 for no motion, -w_d for a
  half turn. Bounded, so an energy difference above w_d between two candidates still wins:
  the prior breaks near-ties (a view of the object's back taken for its front) but never pins.
- **turn** (d = 1 only): -w_t · σ(-s·sign(j - i)·u / sin(scale)) with u = sin θ · (axis · up)
  (up = the camera's -y, OpenCV), the signed turn about the upright camera's vertical axis: a
  step against the direction of travel s costs up to w_t. s (left or right round the object)
  is unknown, so `solve_ordered` solves with both and keeps the higher joint score.

Both terms are bounded by their weights per ordered pair.

`TurnConsistency` is the turn term's other form, on list triples (i, i+1, i+2) instead of a
guessed direction: -w · σ(-u₁u₂ / sin²(scale)), u₁, u₂ the signed turns of the two steps, so
only a reversal between consecutive steps costs (up to w), whichever way the path goes. It needs
no second solve, but pairwise tables cannot hold it: it joins coordinate ascent's scores
(`coordinate_ascent(..., triple=)`), not the MST. A path shot back and forth pays it only where
it turns back, where the pairwise turn term pays on every step against its guessed direction.

Forms and weights were measured on validation renders of ordered paths (bench/ordered.py).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor

from relpose_cli.errors import RelposeError


@dataclass(frozen=True)
class OrderPrior:
    """Pairwise energies from the list order of the images (see the module docstring).

    weights[d-1]: the near term's weight for list distance d; turn_weight: the turn term's;
    turn: the direction of travel (+1 or -1); turn_scale_deg: the turn term's softness.
    """

    weights: tuple[float, ...] = (2.0,)
    turn_weight: float = 0.0
    turn: int = 1
    turn_scale_deg: float = 10.0

    def __post_init__(self) -> None:
        if any(w < 0 for w in self.weights) or self.turn_weight < 0:
            raise RelposeError("order prior weights must be >= 0")
        if self.turn not in (1, -1):
            raise RelposeError("order prior turn must be +1 or -1")

    def with_turn(self, turn: int) -> OrderPrior:
        return replace(self, turn=turn)

    def terms(self, ii: Tensor, jj: Tensor, R: Tensor, blur: float = 1.0) -> Tensor:
        """Energies (P, Q) float32 of pairs (ii, jj) (P,) for R_j_from_i (Q | P×Q, 3, 3).

        blur is accepted for the term protocol and unused: the prior is smooth.
        """
        P, Q = len(ii), R.shape[-3]
        d = (jj.long() - ii.long()).abs()
        w = torch.zeros(P, dtype=torch.float64)
        for k, wk in enumerate(self.weights, start=1):
            w[d == k] = wk
        R = R.double()
        R = R[None].expand(P, Q, 3, 3) if R.ndim == 3 else R
        trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
        out = -w[:, None] * ((3.0 - trace) / 4.0).clamp(0.0, 1.0)  # sin²(θ/2)
        if self.turn_weight > 0:
            # sin θ · axis = (R - Rᵀ)∨ / 2; its component on the camera's up (-y): (R20 - R02)/2
            up = (R[..., 2, 0] - R[..., 0, 2]) / 2.0
            direction = torch.sign((jj.long() - ii.long()).double()) * self.turn
            s = math.sin(math.radians(self.turn_scale_deg))
            against = torch.sigmoid(-direction[:, None] * up / s)
            out = out - self.turn_weight * (d == 1).double()[:, None] * against
        return out.float()

    def describe(self) -> dict:
        """The prior's settings, for a result's `settings`."""
        return {"weights": list(self.weights), "turn_weight": self.turn_weight,
                "turn": self.turn, "turn_scale_deg": self.turn_scale_deg}


def signed_turn(R: Tensor) -> Tensor:
    """sin θ · (axis · up) of rotations R (..., 3, 3), up = the camera's -y: the turn about the
    upright camera's vertical axis, signed."""
    return (R[..., 2, 0] - R[..., 0, 2]) / 2.0


@dataclass(frozen=True)
class TurnConsistency:
    """The triple form of the turn term (module docstring): consecutive steps of the list turn
    the same way. A `coordinate_ascent` triple term; weight 0 is no term."""

    weight: float = 2.0
    scale_deg: float = 10.0

    def _energy(self, a: Tensor, b: Tensor, c: Tensor) -> Tensor:
        """Energies of triples with cameras a, b, c (..., 3, 3) broadcast together."""
        u1 = signed_turn(b @ a.transpose(-1, -2))
        u2 = signed_turn(c @ b.transpose(-1, -2))
        s2 = math.sin(math.radians(self.scale_deg)) ** 2
        return -self.weight * torch.sigmoid(-u1 * u2 / s2)

    def total(self, R: Tensor) -> float:
        """The term's sum over the list's triples of cameras R (N, 3, 3)."""
        R = R.double()
        if self.weight == 0 or R.shape[0] < 3:
            return 0.0
        return float(self._energy(R[:-2], R[1:-1], R[2:]).sum())

    def conditional(self, R: Tensor, k: int, candidates: Tensor) -> Tensor:
        """(Q,) float64: the triples containing camera k, with R_k = each candidate (Q, 3, 3)."""
        R = R.double()
        C = candidates.double()
        n = R.shape[0]
        out = torch.zeros(C.shape[0], dtype=torch.float64)
        if self.weight == 0:
            return out
        for i in range(max(0, k - 2), min(k, n - 3) + 1):
            cams = [C if m == k else R[m][None] for m in (i, i + 1, i + 2)]
            out += self._energy(*cams)
        return out


def solve_ordered(
    prior: OrderPrior,
    build: Callable[[OrderPrior], object],
    solve: Callable[[object], object],
    score: Callable[[object, Tensor], float],
) -> tuple[object, OrderPrior]:
    """Solve with the prior; with a turn term, once per direction of travel, keeping the result
    of the higher joint score (the prior's terms included, which differ only in the sign).

    build(prior) -> scorer; solve(scorer) -> result with `.rotations`; score(scorer, R) -> the
    joint score. Returns (best result, the prior it was solved with).
    """
    turns: Sequence[int] = (1, -1) if prior.turn_weight > 0 else (prior.turn,)
    best = None
    for t in turns:
        p = prior.with_turn(t)
        scorer = build(p)
        res = solve(scorer)
        s = score(scorer, res.rotations)
        if best is None or s > best[0]:
            best = (s, res, p)
    assert best is not None
    return best[1], best[2]


def estimate_rotations_ordered(model, images: Tensor, prior: OrderPrior,
                               triple: TurnConsistency | None = None, seed: int = 0,
                               features: Tensor | None = None):
    """Learned-only rotations of images (N, 3, S, S) in capture order, with the order prior.

    The pipeline of `pipeline.estimate_rotations` (fast table, MST, fast coordinate ascent)
    with `prior` as its pairwise term and `triple` (a `TurnConsistency`, optional) in coordinate
    ascent. features: the images' `encode_images`, when already known. Returns (SolveResult
    whose settings carry `order_prior`, the prior solved with: its turn is the one kept).
    """
    from relpose_cli.inference.pairwise import ModelScorer, compute_table, encode_images
    from relpose_cli.inference.pipeline import FAST_TABLE, SolveResult
    from relpose_cli.inference.solvers import coordinate_ascent, mst
    from relpose_cli.inference.solvers.base import joint_score

    if images.ndim != 4 or images.shape[0] < 2:
        raise RelposeError(f"need at least 2 images (N, 3, S, S), got shape {tuple(images.shape)}")
    with torch.no_grad():
        feats = encode_images(model, images) if features is None else features

    def build(p: OrderPrior) -> ModelScorer:
        with torch.no_grad():
            table = compute_table(model, feats, votes=p, **FAST_TABLE)
        return ModelScorer(model, feats, table, p)

    def solve(scorer: ModelScorer):
        gen = torch.Generator().manual_seed(seed)
        return coordinate_ascent(scorer, mst(scorer).rotations, gen, triple=triple)

    def score(scorer, R: Tensor) -> float:
        with torch.no_grad():
            extra = 0.0 if triple is None else triple.total(R)
            return float(joint_score(scorer, R)) + extra

    res, used = solve_ordered(prior, build, solve, score)
    settings = {"method": "coordinate-ascent", "faithful": False, "seed": seed,
                "geometry": "off", "order_prior": used.describe()}
    if triple is not None:
        settings["order_prior"]["turn_consistency"] = {"weight": triple.weight,
                                                       "scale_deg": triple.scale_deg}
    return SolveResult(res.rotations, res.confidence, res.history, None, settings), used
