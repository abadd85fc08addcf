"""Images -> rotations: features, pairwise table, solver. What `relpose solve` and eval call.

Default (fast) path: the table is computed coarse-to-fine (full HEALPix level 1, then the best
cells refined to level 3), MST on the table, coordinate ascent whose discrete mode choices are
made on the table and whose steps are scored by the MLP itself. faithful=True is the paper:
a full level-3 table (36,864 rotations) for the MST, then 200 random-camera steps with 250,000
uniform samples each, all scored by the MLP.

Two-view geometry (`geometry` = "auto" | "off" | "only", see relpose_cli.inference.geometry):
"auto" adds the factors λ·g_ij of the pairs with a trustworthy SIFT + essential-matrix estimate
to the learned energies (pairs without one keep the learned energy, so no factors = learned
only, bit for bit); "only" solves on the factors alone over a flat table (no model needed);
after the solve, both refine the rotations below the grid resolution over the geometric edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference import geometry as geo
from relpose_cli.inference.pairwise import (
    GridTableScorer,
    ModelScorer,
    PairwiseTable,
    compute_table,
    encode_images,
)
from relpose_cli.inference.solvers import (
    METHODS,
    coordinate_ascent,
    gradient_ascent,
    mst,
    register,
    sequential,
)
from relpose_cli.inference.solvers.base import (
    ProgressFn,
    camera_confidence,
    joint_score,
    orthonormalise,
    regauge,
)
from relpose_cli.log import logger

FAST_TABLE = {"level": 3, "coarse_level": 1, "top_cells": 32}
FAITHFUL_TABLE = {"level": 3, "coarse_level": None, "top_cells": 0}


@dataclass
class SolveResult:
    """rotations (N, 3, 3) float64 R_cam_from_world (R_0 = I), confidence (N,), score history."""

    rotations: Tensor
    confidence: Tensor
    history: list[float]
    table: PairwiseTable
    settings: dict[str, Any] = field(default_factory=dict)


def _task(progress, description: str) -> ProgressFn | None:
    """A (done, total) callback driving one task of a Rich Progress, or None."""
    if progress is None:
        return None
    task = progress.add_task(description, total=None)

    def update(done: int, total: int) -> None:
        progress.update(task, completed=done, total=total)

    return update


def build_scorer(
    model,
    images: Tensor,
    faithful: bool = False,
    level: int | None = None,
    coarse_level: int | None = -1,
    top_cells: int | None = None,
    progress=None,
) -> ModelScorer:
    """Features once per image, then the pairwise table; returns the model-backed scorer.

    level / coarse_level / top_cells override the table settings (coarse_level None = full grid).
    """
    if images.ndim != 4 or images.shape[0] < 2:
        raise RelposeError(f"need at least 2 images (N, 3, S, S), got shape {tuple(images.shape)}")
    table_cfg = dict(FAITHFUL_TABLE if faithful else FAST_TABLE)
    if level is not None:
        table_cfg["level"] = level
    if coarse_level != -1:
        table_cfg["coarse_level"] = coarse_level
    if top_cells is not None:
        table_cfg["top_cells"] = top_cells
    with torch.no_grad():
        feats = encode_images(model, images, progress=_task(progress, "features"))
        table = compute_table(model, feats, progress=_task(progress, "pairs"), **table_cfg)
    return ModelScorer(model, feats, table)


def estimate_geometry_factors(
    images: list[np.ndarray],
    boxes: list | np.ndarray | None,
    Ks: list[np.ndarray] | np.ndarray,
    progress=None,
) -> dict[tuple[int, int], geo.Factor]:
    """Two-view factors of N full images (H, W, 3) uint8 with object boxes and Ks (N, 3, 3).

    `geo.estimate_factors` with a "two-view geometry" task in the Rich `progress` (if given).
    """
    return geo.estimate_factors(images, boxes, Ks, progress=_task(progress, "two-view geometry"))


def _geometry_only_scorer(
    n: int, faithful: bool, level: int | None, factors, weight: float
) -> geo.HybridScorer:
    """The factors alone on a flat table over the HEALPix grid the learned table would use."""
    lv = (FAITHFUL_TABLE if faithful else FAST_TABLE)["level"] if level is None else level
    lost = _unreached(n, factors)
    if lost:
        logger.warning(
            "--geometry only: %d of %d images share no two-view factor with the first image "
            "(directly or through others); their rotations are arbitrary", len(lost), n,
        )
    # geo.geometry_only_scorer's flat table, with the KD-tree nearest lookup of GridTableScorer
    # (TableScorer's dense (Q, G) lookup on the 36,864-rotation grid made a 20-image solve ~60x
    # slower); same energies, same answers.
    grid = healpix_grid(lv)
    flat = GridTableScorer(grid, torch.zeros(n, n, grid.shape[0], dtype=torch.float32))
    return geo.HybridScorer(flat, factors, weight)


def _unreached(n: int, factors) -> list[int]:
    """Images not connected to image 0 through pairs with a factor."""
    links: dict[int, set[int]] = {k: set() for k in range(n)}
    for i, j in factors:
        links[i].add(j)
        links[j].add(i)
    seen, todo = {0}, [0]
    while todo:
        for m in links[todo.pop()] - seen:
            seen.add(m)
            todo.append(m)
    return [k for k in range(n) if k not in seen]


def estimate_rotations(
    model,
    images: Tensor,
    method: str = "coordinate-ascent",
    seed: int = 0,
    iterations: int | None = None,
    samples: int | None = None,
    faithful: bool = False,
    progress=None,
    level: int | None = None,
    coarse_level: int | None = -1,
    top_cells: int | None = None,
    factors: dict[tuple[int, int], geo.Factor] | None = None,
    geometry: str = "off",
    geometry_weight: float = geo.DEFAULT_WEIGHT,
) -> SolveResult:
    """Rotations of N images (N, 3, S, S) by `method` (one of METHODS).

    iterations: coordinate-ascent steps (faithful, default 200) / max sweeps (fast, default 10) /
    gradient-ascent Adam steps (default 200). samples: uniform candidates per step (faithful
    default 250,000; fast default 0). progress: a Rich Progress (tasks features, pairs,
    iterations) or None. factors: two-view factors {(i, j): Factor on R_j_from_i} (from
    `estimate_geometry_factors`); geometry: "off" ignores them, "auto" adds them to the learned
    energies (weight λ = geometry_weight), "only" uses them alone (`model` may then be None and
    only images.shape[0] is read); with factors, "auto" and "only" end with
    `geo.refine_rotations`.
    """
    if method not in METHODS:
        raise RelposeError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    geo.check_mode(geometry)
    factors = dict(factors or {})
    if geometry == "only":
        if images.shape[0] < 2:
            raise RelposeError(f"need at least 2 images, got {images.shape[0]}")
        scorer = _geometry_only_scorer(images.shape[0], faithful, level, factors, geometry_weight)
    else:
        scorer = build_scorer(model, images, faithful, level, coarse_level, top_cells, progress)
        if geometry == "auto" and factors:
            scorer = geo.HybridScorer(scorer, factors, geometry_weight)
    gen = torch.Generator().manual_seed(seed)
    if method == "sequential":
        res = sequential(scorer)
    elif method == "mst":
        res = mst(scorer)
    elif method == "coordinate-ascent":
        init = mst(scorer).rotations
        res = coordinate_ascent(
            scorer, init, gen, faithful=faithful, iterations=iterations, samples=samples,
            progress=_task(progress, "iterations"),
        )
    else:
        init = mst(scorer).rotations
        res = gradient_ascent(
            scorer, init, iterations=200 if iterations is None else iterations,
            progress=_task(progress, "iterations"),
        )
    rotations, confidence = res.rotations, res.confidence
    refined = geometry != "off" and bool(factors)
    if refined:
        rotations = geo.refine_rotations(rotations, factors)
        confidence = camera_confidence(scorer, rotations)
    # the geometry-only scorer has no model table (and makes no MLP evaluations)
    table = getattr(scorer, "table", None)
    if table is None:
        table = PairwiseTable(scorer.grid, scorer.energies, 0)
    settings = {
        "method": method,
        "faithful": faithful,
        "seed": seed,
        "iterations": iterations,
        "samples": samples,
        "evaluations": table.evaluations + int(getattr(scorer, "evaluations", 0)),
        "grid_level": _level_of(table.grid.shape[0]),
        "geometry": geometry,
        "geometry_weight": float(geometry_weight),
        "geometry_factors": len(factors) if geometry != "off" else 0,
        "geometry_refined": refined,
    }
    return SolveResult(rotations, confidence, res.history, table, settings)


def _level_of(size: int) -> int | None:
    for lv in range(6):
        if 72 * 8**lv == size:
            return lv
    return None


def register_rotations(
    model,
    images: Tensor,
    fixed: dict[int, Tensor],
    seed: int = 0,
    samples: int = 2000,
    progress=None,
) -> SolveResult:
    """Add cameras for the images not in `fixed` (index -> (3, 3) R_cam_from_world), old kept."""
    scorer = build_scorer(model, images, progress=progress)
    new = [k for k in range(images.shape[0]) if k not in fixed]
    if not new:
        raise RelposeError("no new images to register: every image already has a camera")
    gen = torch.Generator().manual_seed(seed)
    R = register(scorer, fixed, new, gen, samples=samples)
    with torch.no_grad():
        history = [float(joint_score(scorer, R))]
    settings = {"method": "register", "seed": seed, "samples": samples, "new": new}
    return SolveResult(R, camera_confidence(scorer, R), history, scorer.table, settings)


def pairwise_accuracy(
    R_pred: Tensor | np.ndarray, R_gt: Tensor | np.ndarray, thresholds=(15.0, 30.0)
) -> dict[float, float]:
    """Acc@threshold (fraction) of all ordered pairs' relative rotation errors (gauge-free)."""
    from relpose_cli.eval.metrics import accuracy, relative_rotation_errors

    errors = relative_rotation_errors(R_pred, R_gt)
    return {t: accuracy(errors, t) for t in thresholds}


MIN_REGISTERED = 3  # fewer COLMAP-registered images than this: solve learned-only


def colmap_hybrid_rotations(
    model, images: Tensor, recon, seed: int = 0, progress=None
) -> SolveResult:
    """Hybrid v2: COLMAP's cameras kept fixed, the learned energies place the rest.

    recon: a `colmap_engine.Reconstruction` of the same N images. With fewer than
    MIN_REGISTERED registered images this is exactly `estimate_rotations(model, images,
    seed=seed)` (learned only, geometry off). Otherwise the joint learned solution (MST, then
    coordinate ascent) is rotated onto COLMAP's frame (the rotation that best maps its
    registered cameras onto COLMAP's), those cameras are replaced by COLMAP's, and coordinate
    ascent moves only the others against all pairs. Starting from the joint solution, rather
    than adding the other cameras one by one to the registered ones, keeps what the pairs among
    the unregistered images say.
    """
    n = images.shape[0]
    registered = {k: torch.as_tensor(R, dtype=torch.float64) for k, R in recon.rotations.items()
                  if 0 <= k < n}
    extra = {"geometry": "colmap", "colmap_mapper": recon.mapper,
             "colmap_registered": len(registered)}
    if len(registered) < MIN_REGISTERED:
        res = estimate_rotations(model, images, seed=seed, progress=progress)
        res.settings.update(extra, colmap_used=False)
        return res
    scorer = build_scorer(model, images, progress=progress)
    gen = torch.Generator().manual_seed(seed)
    new = [k for k in range(n) if k not in registered]
    if new:
        learned = coordinate_ascent(scorer, mst(scorer).rotations, gen).rotations.double()
        keys = sorted(registered)
        # the rotation G maximising Σ tr(Gᵀ R_kᵀ C_k) is the nearest rotation to Σ R_kᵀ C_k
        init = learned @ orthonormalise(sum(learned[k].T @ registered[k] for k in keys))
        for k in keys:
            init[k] = registered[k]
        R = coordinate_ascent(scorer, init, gen, free=new,
                              progress=_task(progress, "iterations")).rotations
    else:
        R = torch.stack([registered[k] for k in range(n)])
    with torch.no_grad():
        history = [float(joint_score(scorer, R))]
    R = regauge(R)
    settings = {"method": "coordinate-ascent", "seed": seed, "new": new, **extra,
                "colmap_used": True}
    return SolveResult(R, camera_confidence(scorer, R), history, scorer.table, settings)
