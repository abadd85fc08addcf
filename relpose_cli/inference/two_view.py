"""Two-view rotations for the photos no mapper registers: their verified pairs as an energy.

A photo no mapper registers may still share a verified two-view geometry with a registered
photo or another unregistered one. `colmap_engine` asks COLMAP for those pairs' relative poses
(`verified_rotations`: its own verification run again on a copy of the matched database with
`compute_relative_pose`, which the mapping database leaves off), and `TwoViewTerm` adds each
such rotation to the learned energies of its pair (`scorer.PairTerm`) as a bump peaked at the
two-view rotation. `sources` says afterwards which photos the two-view rotations placed
(cams.json's `source` "two-view").
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from relpose_cli.log import logger

if TYPE_CHECKING:  # torch only where the learned solve runs, not in colmap_engine's import
    from torch import Tensor

# A pair's rotation enters the solve where its verified geometry has at least MIN_INLIERS
# inlier matches and is a general epipolar one (COLMAP's CALIBRATED / UNCALIBRATED)
MIN_INLIERS = 30
# The bump: WEIGHT nats at the two-view rotation, falling off as a Gaussian of the angle with
# SIGMA_DEG (widened on a coarse table to its spacing, `TwoViewTerm.terms`)
WEIGHT = 100.0
SIGMA_DEG = 5.0
# A photo's source is "two-view" where its final rotation is within AGREE_DEG of a two-view
# rotation to a reconstruction or two-view photo
AGREE_DEG = 5.0


@dataclass(frozen=True)
class TwoView:
    """R_j_from_i (3, 3) of the ordered pair (i, j) from its verified geometry, and its
    inlier matches."""

    R: np.ndarray
    inliers: int


def verified_rotations(pycolmap, database: Path, work: Path, names: Sequence[str],
                       registered: Sequence[int], seed: int,
                       min_inliers: int = MIN_INLIERS) -> dict[tuple[int, int], TwoView]:
    """{(i, j): TwoView} (i < j, image indices into `names`) of the verified general pairs of
    `database` with at least min_inliers inliers and a photo not in `registered`, their
    rotations from COLMAP's verification run again on a copy under `work`. A failure is one
    warning line and no pairs: the reconstruction stands without them."""
    try:
        return _verified_rotations(pycolmap, database, work, names, registered, seed,
                                   min_inliers)
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError / ValueError
        logger.warning("no two-view rotations (%s: %s)", type(e).__name__, e)
        return {}


def _verified_rotations(pycolmap, database, work, names, registered, seed, min_inliers):
    from relpose_cli.inference.learned_geometry import pose_verification, two_view_rotations

    index = {n: k for k, n in enumerate(names)}
    done = set(registered)

    def usable(inliers: int, config: str) -> bool:
        return inliers >= min_inliers and config in ("CALIBRATED", "UNCALIBRATED")

    pairs = [(n1, n2) for (n1, n2), (_, inliers, config)
             in two_view_rotations(pycolmap, database).items()
             if n1 in index and n2 in index and not (index[n1] in done and index[n2] in done)
             and usable(inliers, config)]
    if not pairs:
        return {}
    copy = work / "two-view.db"
    shutil.copyfile(database, copy)
    db = pycolmap.Database.open(copy)
    try:  # deleted, so that verification runs on these pairs again
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for n1, n2 in pairs:
            db.delete_two_view_geometry(ids[n1], ids[n2])
    finally:
        db.close()
    pairs_file = work / "two-view-pairs.txt"
    pairs_file.write_text("".join(f"{n1} {n2}\n" for n1, n2 in pairs))
    pycolmap.verify_matches(copy, pairs_file, pose_verification(pycolmap, seed))
    again = set(pairs)
    out: dict[tuple[int, int], TwoView] = {}
    for (n1, n2), (R, inliers, config) in two_view_rotations(pycolmap, copy).items():
        if (n1, n2) in again and R is not None and usable(inliers, config):
            a, b = index[n1], index[n2]  # R = R_b @ R_a.T
            out[min(a, b), max(a, b)] = TwoView(R if a < b else R.T, inliers)
    return out


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    c = (np.trace(A.T @ B) - 1) / 2
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


class TwoViewTerm:
    """`scorer.PairTerm`: for each pair with a two-view rotation R_tv, weight x
    exp(-angle(R, R_tv)^2 / 2 sigma^2) nats (through cos: (cos angle - 1) / sigma^2), added to
    the learned energy of R; zero for the other pairs. Bounded, so a wrong two-view rotation
    adds a mode rather than erasing the learned ones."""

    def __init__(self, n: int, pairs: dict[tuple[int, int], TwoView],
                 weight: float = WEIGHT, sigma_deg: float = SIGMA_DEG) -> None:
        import torch

        self.weight = float(weight)
        self.sigma = math.radians(sigma_deg)
        self.rot = torch.zeros(n, n, 3, 3, dtype=torch.float32)
        self.has = torch.zeros(n, n, dtype=torch.bool)
        for (a, b), tv in pairs.items():
            R = torch.as_tensor(tv.R, dtype=torch.float32)
            self.rot[a, b], self.rot[b, a] = R, R.T
            self.has[a, b] = self.has[b, a] = True

    def terms(self, ii: Tensor, jj: Tensor, R: Tensor, blur: float = 1.0) -> Tensor:
        import torch

        sigma = self.sigma * max(1.0, float(blur))
        Rtv = self.rot[ii, jj]  # (P, 3, 3)
        Rf = R.float()
        if Rf.ndim == 3:
            trace = torch.einsum("pab,qab->pq", Rtv, Rf)
        else:
            trace = torch.einsum("pab,pqab->pq", Rtv, Rf)
        cos = ((trace - 1) / 2).clamp(-1.0, 1.0)
        bump = self.weight * torch.exp((cos - 1) / sigma**2)
        return bump * self.has[ii, jj][:, None].to(bump.dtype)


def sources(R: np.ndarray, kinds: Sequence[str], pairs: dict[tuple[int, int], TwoView],
            limit: float = AGREE_DEG) -> list[str]:
    """cams.json's `source` of each photo: "two-view" for a photo not from the reconstruction
    whose final rotation (R (N, 3, 3) R_cam_from_world) is within `limit` degrees of a two-view
    rotation to a reconstruction or two-view photo, `kinds` otherwise. Such a partner is one
    whose own rotation agrees with that pair too, so one agreeing pair makes both two-view."""
    out = list(kinds)
    for (a, b), tv in pairs.items():
        if _angle_deg(R[b] @ R[a].T, tv.R) <= limit:
            for k in (a, b):
                if out[k] != "reconstruction":
                    out[k] = "two-view"
    return out
