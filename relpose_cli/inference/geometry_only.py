"""The reconstruction alone as a solve's result, with no model and no torch: `--geometry only`,
and `--geometry auto` where COLMAP registered every photo, so the command never imports torch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relpose_cli.log import logger


@dataclass
class GeometryResult:
    """rotations (N, 3, 3) float64 R_cam_from_world (the first registered camera I), confidence
    (N,) 1 for registered photos and 0 for the others, the solver settings cams.json records."""

    rotations: np.ndarray
    confidence: np.ndarray
    settings: dict[str, Any] = field(default_factory=dict)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to the 3 x 3 matrix M (SVD, determinant +1)."""
    u, _, vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def colmap_only_rotations(recon, n: int, geometry: str = "only") -> GeometryResult:
    """The reconstruction's registered cameras as COLMAP has them, gauged so the first
    registered one is I; every other image gets I and confidence 0 (one warning line names how
    many). geometry: the mode recorded in the settings ("only", or "auto" with every photo
    registered)."""
    registered = sorted(k for k in recon.rotations if 0 <= k < n)
    R = np.tile(np.eye(3), (n, 1, 1))
    confidence = np.zeros(n)
    if registered:
        anchor = np.asarray(recon.rotations[registered[0]], np.float64).T
        for k in registered:
            R[k] = nearest_rotation(np.asarray(recon.rotations[k], np.float64) @ anchor)
            confidence[k] = 1.0
    if len(registered) < n:
        logger.warning("--geometry only: COLMAP registered %d of %d images; the others keep "
                       "the identity rotation (confidence 0)", len(registered), n)
    settings = {"method": "colmap", "geometry": geometry, "colmap_mapper": recon.mapper,
                "colmap_counts": dict(recon.counts),
                "colmap_registered": len(registered),
                "colmap_weak": len(recon.weak),
                "colmap_verified_edges": recon.verified_edges}
    if getattr(recon, "learned", None):  # the learned front end's run: pairs, seconds a step
        settings["colmap_learned"] = dict(recon.learned)
    if geometry == "auto":
        settings["colmap_used"] = True
    return GeometryResult(R, confidence, settings)
