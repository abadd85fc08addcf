"""Estimators for the evaluation protocol: the RelPose solvers, the regression baseline, COLMAP.

An Estimator maps the Views of one sample and a method name to rotations (see `evaluate`); the
geometry methods ("hybrid", "geometry-only") run `relpose solve`'s reconstruction on the frames.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.eval.evaluate import GEOMETRY_METHODS, Estimator, Views
from relpose_cli.inference.options import SolveOptions


def reconstruct_frames(frames: list[np.ndarray], boxes: np.ndarray | None, seed: int = 0,
                       frontend: str | None = None):
    """`colmap_engine.reconstruct` of in-memory frames (written as PNGs to a temporary folder),
    keypoints where `relpose solve` takes them: inside the boxes only when the background
    stands still (`folder.keypoint_region`); frontend: `SolveOptions.geometry_frontend()`."""
    import tempfile

    from PIL import Image

    from relpose_cli.data.background import still_background
    from relpose_cli.inference.colmap_engine import reconstruct

    with tempfile.TemporaryDirectory(prefix="relpose-eval-") as tmp:
        paths = []
        for k, frame in enumerate(frames):
            paths.append(Path(tmp) / f"{k:03d}.png")
            Image.fromarray(frame).save(paths[-1])
        sizes = [(f.shape[1], f.shape[0]) for f in frames]
        if boxes is not None and not still_background(paths, sizes, list(boxes)):
            boxes = None
        return reconstruct(paths, sizes, None if boxes is None else list(boxes), seed=seed,
                           frontend=frontend)


def model_estimator(
    model: Any | None,
    regression: Any | None = None,
    opts: SolveOptions = SolveOptions(),
    register_samples: int = 2000,
) -> Estimator:
    """An Estimator running RelPose solvers (`model`), the regression baseline and COLMAP.

    model: a RelPoseModel (needed for the pipeline methods, novel-view and hybrid); regression: a
    RegressionModel (needed for "regression"). opts: the solve settings (iterations and samples
    overrides; each method sets its own method, faithful and the sequence's seed; the
    "-faithful" method uses the paper's settings). "hybrid" and "geometry-only" are
    `relpose solve --geometry auto` / `only` on Views.frames / boxes (the reconstruction inside
    the timed call).
    """
    import torch

    from relpose_cli.data.images import to_tensor

    def needs(obj: Any, method: str, what: str) -> Any:
        if obj is None:
            raise RelposeError(f"method {method} needs {what}")
        return obj

    def estimate(views: Views, method: str) -> np.ndarray:
        if method == "colmap":
            from relpose_cli.eval.colmap_baseline import colmap_rotations

            return colmap_rotations(views.crops, views.paths, views.seed)[0]
        if method == "regression":
            from relpose_cli.model.regression import regression_rotations

            reg = needs(regression, method, "--regression-weights")
            return regression_rotations(reg, to_tensor(list(views.crops))).numpy()
        images = to_tensor(list(views.crops))
        base = replace(opts, method="coordinate-ascent", faithful=False, seed=views.seed)
        if method in GEOMETRY_METHODS:
            from relpose_cli.inference.geometry_only import colmap_only_rotations
            from relpose_cli.inference.pipeline import colmap_hybrid_rotations

            frames = needs(views.frames, method, "full frames (Views.frames)")
            recon = reconstruct_frames(frames, views.boxes, views.seed,
                                       opts.geometry_frontend())
            if GEOMETRY_METHODS[method] == "only":
                return colmap_only_rotations(recon, len(frames)).rotations
            net = needs(model, method, "a RelPose model (--weights)")
            with torch.no_grad():
                res = colmap_hybrid_rotations(net, images, recon, base)
            return res.rotations.detach().double().numpy()
        net = needs(model, method, "a RelPose model (--weights)")
        if method == "novel-view":
            from relpose_cli.inference.pipeline import register_rotations

            known = needs(views.known, method, "known rotations")
            fixed = {k: torch.as_tensor(R) for k, R in enumerate(known)}
            with torch.no_grad():
                res = register_rotations(net, images, fixed,
                                         replace(base, samples=register_samples))
            return res.rotations.detach().double().numpy()
        from relpose_cli.inference.pipeline import estimate_rotations

        solve = replace(base, method=method.removesuffix("-faithful"),
                        faithful=method.endswith("-faithful"))
        with torch.no_grad():
            res = estimate_rotations(net, images, solve)
        return res.rotations.detach().double().numpy()

    return estimate
