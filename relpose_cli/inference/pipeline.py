"""Images -> rotations: features, pairwise table, solver. What `relpose solve` and eval call.

Default (fast) path: the table is computed coarse-to-fine (full HEALPix level 1, then the best
cells refined to level 3), MST on the table, coordinate ascent whose discrete mode choices are
made on the table and whose steps are scored by the MLP itself. faithful=True is the paper:
a full level-3 table (36,864 rotations) for the MST, then 200 random-camera steps with 250,000
uniform samples each, all scored by the MLP.

Geometry (`relpose solve --geometry`, relpose_cli.inference.colmap_engine): pycolmap's
reconstruction of the photos, where it registers at least MIN_REGISTERED of them, gives fixed
cameras and the learned energies place the rest (`colmap_hybrid_rotations`); with fewer, the
result is the learned solve bit for bit. Registered cameras the learned model contradicts
(`learned_check`) are placed like unregistered ones. The reconstruction alone is
`geometry_only.colmap_only_rotations`, which needs no torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from relpose_cli.errors import RelposeError
from relpose_cli.inference import learned_check
from relpose_cli.inference.colmap_engine import MIN_REGISTERED
from relpose_cli.inference.options import SolveOptions
from relpose_cli.inference.pairwise import (
    ModelScorer,
    PairwiseTable,
    compute_table,
    encode_images,
)
from relpose_cli.inference.scorer import PairTerm
from relpose_cli.inference.solvers import (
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


@dataclass
class SolveResult:
    """rotations (N, 3, 3) float64 R_cam_from_world (R_0 = I), confidence (N,), score history."""

    rotations: Tensor
    confidence: Tensor
    history: list[float]
    table: PairwiseTable | None  # None for the geometry alone (no model)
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
    opts: SolveOptions = SolveOptions(),
    progress=None,
    pair_term: PairTerm | None = None,
) -> ModelScorer:
    """Features once per image, then the pairwise table (`opts.table()`); returns the
    model-backed scorer. pair_term: an extra energy added to the model's everywhere."""
    if images.ndim != 4 or images.shape[0] < 2:
        raise RelposeError(f"need at least 2 images (N, 3, S, S), got shape {tuple(images.shape)}")
    with torch.no_grad():
        feats = encode_images(model, images, progress=_task(progress, "features"))
        table = compute_table(model, feats, progress=_task(progress, "pairs"),
                              pair_term=pair_term, **opts.table())
    return ModelScorer(model, feats, table, pair_term)


def estimate_rotations(
    model,
    images: Tensor,
    opts: SolveOptions = SolveOptions(),
    progress=None,
    pair_term: PairTerm | None = None,
) -> SolveResult:
    """Rotations of N images (N, 3, S, S) by `opts.method` (learned only). progress: a Rich
    Progress (tasks features, pairs, iterations) or None."""
    opts.validate()
    return solve_on(build_scorer(model, images, opts, progress, pair_term), opts, progress)


def solve_on(scorer: ModelScorer, opts: SolveOptions = SolveOptions(),
             progress=None) -> SolveResult:
    """`estimate_rotations` on a scorer that is already built."""
    gen = torch.Generator().manual_seed(opts.seed)
    if opts.method == "sequential":
        res = sequential(scorer)
    elif opts.method == "mst":
        res = mst(scorer)
    elif opts.method == "coordinate-ascent":
        init = mst(scorer).rotations
        res = coordinate_ascent(
            scorer, init, gen, faithful=opts.faithful, iterations=opts.iterations,
            samples=opts.samples, progress=_task(progress, "iterations"),
        )
    else:
        init = mst(scorer).rotations
        res = gradient_ascent(
            scorer, init, iterations=200 if opts.iterations is None else opts.iterations,
            progress=_task(progress, "iterations"),
        )
    return SolveResult(res.rotations, res.confidence, res.history, scorer.table,
                       _settings(scorer, opts))


def _settings(scorer: ModelScorer, opts: SolveOptions) -> dict:
    """The solver settings a SolveResult reports (cams.json's `solver`)."""
    table = scorer.table
    return {
        "method": opts.method,
        "faithful": opts.faithful,
        "seed": opts.seed,
        "iterations": opts.iterations,
        "samples": opts.samples,
        "evaluations": table.evaluations + int(getattr(scorer, "evaluations", 0)),
        "grid_level": _level_of(table.grid.shape[0]),
        "geometry": "off",
    }


def _level_of(size: int) -> int | None:
    for lv in range(6):
        if 72 * 8**lv == size:
            return lv
    return None


def register_rotations(
    model,
    images: Tensor,
    fixed: dict[int, Tensor],
    opts: SolveOptions = SolveOptions(),
    progress=None,
    pair_term: PairTerm | None = None,
) -> SolveResult:
    """Add cameras for the images not in `fixed` (index -> (3, 3) R_cam_from_world), old kept.
    The table is the fast default one; opts.samples candidates a camera (default 2,000)."""
    scorer = build_scorer(model, images, progress=progress, pair_term=pair_term)
    new = [k for k in range(images.shape[0]) if k not in fixed]
    if not new:
        raise RelposeError("no new images to register: every image already has a camera")
    samples = 2000 if opts.samples is None else opts.samples
    gen = torch.Generator().manual_seed(opts.seed)
    R = register(scorer, fixed, new, gen, samples=samples)
    with torch.no_grad():
        history = [float(joint_score(scorer, R))]
    settings = {"method": "register", "seed": opts.seed, "samples": samples, "new": new}
    return SolveResult(R, camera_confidence(scorer, R), history, scorer.table, settings)


def pairwise_accuracy(
    R_pred: Tensor | np.ndarray, R_gt: Tensor | np.ndarray, thresholds=(15.0, 30.0)
) -> dict[float, float]:
    """Acc@threshold (fraction) of all ordered pairs' relative rotation errors (gauge-free)."""
    from relpose_cli.eval.metrics import accuracy, relative_rotation_errors

    errors = relative_rotation_errors(R_pred, R_gt)
    return {t: accuracy(errors, t) for t in thresholds}




def colmap_hybrid_rotations(
    model,
    images: Tensor,
    recon,
    opts: SolveOptions = SolveOptions(),
    progress=None,
    scorer: ModelScorer | None = None,
    pair_term: PairTerm | None = None,
) -> SolveResult:
    """Hybrid v2 (`relpose solve`'s default): COLMAP's cameras kept, the learned energies place
    the rest. scorer: the images' `build_scorer` when it is already built (pair_term unused).
    opts.check: first drop the weakly supported cameras (`Reconstruction.weak`) the learned
    model contradicts (`learned_check`); they are placed like unregistered ones. A well
    supported camera is never dropped.

    recon: a `colmap_engine.Reconstruction` of the same N images; its `two_view` rotations
    (pairs with an unregistered photo) join the learned energies (`two_view.TwoViewTerm`)
    unless `pair_term` or `scorer` is given. The learned solve is
    `estimate_rotations` with the same options; with fewer than MIN_REGISTERED registered
    images it is the result, bit for bit. Otherwise the learned solution is rotated onto
    COLMAP's frame (the rotation that best maps its registered cameras onto COLMAP's), those
    cameras are replaced by COLMAP's, and coordinate ascent moves only the others against all
    pairs. Starting from the joint solution, rather than adding the other cameras one by one to
    the registered ones, keeps what the pairs among the unregistered images say.
    """
    opts.validate()
    n = images.shape[0]
    pairs = {ab: tv for ab, tv in getattr(recon, "two_view", {}).items() if max(ab) < n}
    if scorer is None:
        if pair_term is None and pairs:
            from relpose_cli.inference.two_view import TwoViewTerm

            pair_term = TwoViewTerm(n, pairs)
        scorer = build_scorer(model, images, opts, progress, pair_term)
    registered = {k: torch.as_tensor(R, dtype=torch.float64) for k, R in recon.rotations.items()
                  if 0 <= k < n}
    weak = [k for k in recon.weak if k in registered]
    contradicted = (learned_check.contradicted_cameras(scorer, registered, weak)
                    if opts.check and weak and len(registered) >= MIN_REGISTERED else [])
    extra = {"geometry": "auto", "colmap_mapper": recon.mapper,
             "colmap_counts": dict(recon.counts),  # images each mapper registered
             "colmap_registered": len(registered),
             "colmap_weak": len(weak),  # registered, not well supported
             "colmap_contradicted": contradicted,  # the learned model's veto (learned_check)
             "colmap_verified_edges": recon.verified_edges,
             "two_view_pairs": len(pairs)}  # pairs whose two-view rotation is an energy
    if getattr(recon, "learned", None):  # the learned front end's run: pairs, seconds a step
        extra["colmap_learned"] = dict(recon.learned)
    for k in contradicted:
        del registered[k]
    if contradicted:
        logger.info("the learned model contradicts %d of the %d registered cameras (images %s); "
                    "they are placed like unregistered ones", len(contradicted),
                    len(registered) + len(contradicted), contradicted)
    new = [k for k in range(n) if k not in registered]
    if len(registered) < MIN_REGISTERED or new:
        learned = solve_on(scorer, opts, progress)
        settings = learned.settings
    else:  # every image registered: the learned solve would be thrown away
        settings = _settings(scorer, opts)
    if len(registered) < MIN_REGISTERED:
        learned.settings.update(extra, colmap_used=False)
        return learned
    if new:
        R_learned = learned.rotations.double()
        keys = sorted(registered)
        # the rotation G maximising Σ tr(Gᵀ R_kᵀ C_k) is the nearest rotation to Σ R_kᵀ C_k
        init = R_learned @ orthonormalise(sum(R_learned[k].T @ registered[k] for k in keys))
        for k in keys:
            init[k] = registered[k]
        gen = torch.Generator().manual_seed(opts.seed)
        R = coordinate_ascent(scorer, init, gen, free=new,
                              progress=_task(progress, "placing")).rotations
    else:
        R = torch.stack([registered[k] for k in range(n)])
    with torch.no_grad():
        history = [float(joint_score(scorer, R))]
    R = regauge(R)
    settings = {**settings, "new": new, **extra, "colmap_used": True}
    return SolveResult(R, camera_confidence(scorer, R), history, scorer.table, settings)
