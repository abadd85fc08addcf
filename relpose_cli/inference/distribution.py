"""P(R | I1, I2) for one image pair: energies on many rotations, softmax, modes, entropy."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from relpose_cli.geometry.rotations import geodesic_distance


@dataclass
class PairDistribution:
    """A discretised distribution over R_2_from_1: rotations (Q, 3, 3), energies and probs (Q,)."""

    rotations: Tensor
    energies: Tensor
    probs: Tensor

    @property
    def entropy(self) -> float:
        """Shannon entropy (nats) of the discrete distribution over the sampled rotations."""
        p = self.probs.clamp_min(1e-30)
        return float(-(p * p.log()).sum())

    def log_probs(self) -> Tensor:
        return torch.log_softmax(self.energies, 0)


@torch.no_grad()
def pair_distribution(
    model, feat1: Tensor, feat2: Tensor, rotations: Tensor, chunk: int = 65536
) -> PairDistribution:
    """Energies of `rotations` (Q, 3, 3) as R_2_from_1 for one pair of features (D,) -> softmax."""
    pair = model.pair_embedding(feat1[None], feat2[None])
    parts = [
        model.score(pair, model.query_embedding(rotations[s : s + chunk]))[0]
        for s in range(0, len(rotations), chunk)
    ]
    energies = torch.cat(parts)
    return PairDistribution(rotations, energies, torch.softmax(energies, 0))


@dataclass
class Mode:
    rotation: Tensor  # (3, 3)
    probability: float  # mass assigned to the mode
    peak: float  # probability of the single best rotation


def find_modes(
    dist: PairDistribution, radius_deg: float = 15.0, top: int = 5, min_mass: float = 0.0
) -> list[Mode]:
    """Greedy non-maximum suppression: repeatedly take the most probable unassigned rotation as a
    mode and assign it the mass of every unassigned rotation within `radius_deg` of it."""
    probs = dist.probs
    order = probs.argsort(descending=True)
    assigned = torch.zeros_like(probs, dtype=torch.bool)
    radius = math.radians(radius_deg)
    modes: list[Mode] = []
    for idx in order[: min(len(order), 5000)].tolist():
        if assigned[idx]:
            continue
        near = (
            geodesic_distance(dist.rotations[idx].expand_as(dist.rotations), dist.rotations)
            < radius
        ) & ~assigned
        assigned |= near
        mass = float(probs[near].sum())
        if mass < min_mass:
            continue
        modes.append(Mode(dist.rotations[idx], mass, float(probs[idx])))
        if len(modes) >= top:
            break
    return modes


def count_separated_modes(
    dist: PairDistribution, separation_deg: float = 45.0, min_mass: float = 0.1
) -> int:
    """Modes of at least `min_mass` each, at least `separation_deg` apart (the symmetry test)."""
    return len(find_modes(dist, separation_deg, top=10, min_mass=min_mass))
