"""Translations and 3D points from the geometry's own model, in the final cameras' frame.

The final cameras (cams.json) are object-facing: the object's centre is the world origin and
every camera sits at t = (0, 0, d). Where the reconstruction placed a camera whose rotation was
kept, its own translation is better; `geometry_cameras` brings the model's poses into the final
frame by the similarity that maps its cameras' rotations onto the final ones, the point nearest
to their optical axes onto the origin, and their mean distance from it onto d, and records per
image where the rotation came from (`source`: reconstruction | learned) and which translation it
has (`translation`: reconstruction | object-facing).

`triangulate` re-triangulates every track of the model with the final cameras (linear
triangulation from the observations in the images whose translation is the reconstruction's,
undistorted by the model's own camera; observations off by more than MAX_ERROR px dropped, at
least MIN_ANGLE degrees of triangulation angle), for `export.colmap` to write the 2D points of
every registered image and points3D.txt with colour, error and track.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.cameras import Cameras
from relpose_cli.inference.sparse_model import SparseImage, SparseModel
from relpose_cli.log import logger

SOURCES = ("reconstruction", "two-view", "learned")
TRANSLATIONS = ("reconstruction", "object-facing")
MAX_ERROR = 4.0  # px, COLMAP's triangulation filter
MIN_ANGLE = 1.5  # degrees, COLMAP's triangulation filter


def _nearest_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def object_frame(R_model: np.ndarray, t_model: np.ndarray, R_final: np.ndarray,
                 distance: float) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(A, c, s) with X_model = c + A @ X_final / s for cameras (K, 3, 3) / (K, 3) of the model
    and their final rotations (K, 3, 3): A the rotation best mapping R_model @ A onto R_final, c
    the point nearest to the cameras' optical axes (the object), s so that their mean distance
    from c is `distance`. None for fewer than two cameras or (near-)parallel axes."""
    if len(R_model) < 2:
        return None
    A = _nearest_rotation(sum(Rm.T @ Rf for Rm, Rf in zip(R_model, R_final, strict=True)))
    centres = -np.einsum("kji,kj->ki", R_model, t_model)
    axes = R_model[:, 2, :]
    M = np.zeros((3, 3))
    b = np.zeros(3)
    for C, a in zip(centres, axes, strict=True):
        P = np.eye(3) - np.outer(a, a)
        M += P
        b += P @ C
    w = np.linalg.eigvalsh(M)
    if w[0] < 1e-3 * w[-1]:
        return None
    c = np.linalg.solve(M, b)
    mean = float(np.linalg.norm(centres - c, axis=1).mean())
    if not mean > 0:
        return None
    return A, c, distance / mean


def reconstructed_indices(settings: dict, recon, n: int) -> list[int]:
    """The images whose final rotation is the reconstruction's, from a `SolveResult`'s settings
    and the `colmap_engine.Reconstruction` it used: under --geometry only every registered one;
    under auto, when the hybrid kept the geometry (`colmap_used`), the registered ones the
    learned model did not contradict; else none."""
    if recon is None:
        return []
    registered = sorted(k for k in recon.rotations if 0 <= k < n)
    if settings.get("geometry") == "only":
        return registered
    if settings.get("geometry") == "auto" and settings.get("colmap_used"):
        dropped = set(settings.get("colmap_contradicted") or [])
        return [k for k in registered if k not in dropped]
    return []


def geometry_cameras(cams: Cameras, sparse: SparseModel | None,
                     from_reconstruction: Sequence[int], distance: float = 1.0,
                     groups: Sequence[int] | None = None) -> tuple[Cameras, list[dict]]:
    """The final cameras with the reconstruction's translations where it placed them, and the
    per-image cams.json fields (`source`, `translation`, `camera` when `groups` are given).

    cams: object-facing cameras (`Cameras.object_facing`); from_reconstruction: indices of the
    images whose rotation is the reconstruction's (registered and kept); sparse: the model they
    came from (`Reconstruction.sparse`), None to keep every translation object-facing."""
    from_rec = sorted({int(k) for k in from_reconstruction if 0 <= k < len(cams)})
    by_name = {im.name: im for im in sparse.images} if sparse is not None else {}
    placed = [k for k in from_rec if cams.names[k] in by_name]
    frame = None
    if placed:
        ims = [by_name[cams.names[k]] for k in placed]
        frame = object_frame(np.stack([im.R for im in ims]), np.stack([im.t for im in ims]),
                             cams.R[placed], distance)
    t = cams.t.copy()
    kinds = ["object-facing"] * len(cams)
    if frame is not None:
        A, c, s = frame
        for k in placed:
            im = by_name[cams.names[k]]
            t[k] = s * (im.R @ c + im.t)
            kinds[k] = "reconstruction"
        # the final rotation R_f = R_model @ A of a kept camera: check it is what cams holds
        err = max(_angle(by_name[cams.names[k]].R @ A, cams.R[k]) for k in placed)
        if err > 1e-3:
            logger.warning("the kept cameras differ from the model's by up to %.2f degrees", err)
    elif placed:
        logger.info("too few reconstructed cameras to place the object: object-facing "
                    "translations for all")
    out = Cameras(cams.names, cams.R, t, cams.focal, cams.width, cams.height, cams.confidence,
                  dict(cams.meta))
    fields = []
    for k in range(len(cams)):
        f = {"source": "reconstruction" if k in from_rec else "learned",
             "translation": kinds[k]}
        if groups is not None:
            f["camera"] = int(groups[k])
        fields.append(f)
    return out, fields


def _angle(A: np.ndarray, B: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(A.T @ B) - 1) / 2, -1.0, 1.0)))


def undistorted(im: SparseImage) -> np.ndarray:
    """The image's 2D points (n, 2) with the model camera's distortion removed, in its pixels."""
    model, _, _, p = im.camera
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return im.xy.copy()
    if model not in ("SIMPLE_RADIAL", "RADIAL"):
        raise ValueError(f"cannot undistort a {model} camera")
    f, cx, cy = p[0], p[1], p[2]
    k1, k2 = p[3], (p[4] if model == "RADIAL" else 0.0)
    d = (im.xy - [cx, cy]) / f
    u = d.copy()
    for _ in range(20):  # fixed point of d = u (1 + k1 r^2 + k2 r^4)
        r2 = (u**2).sum(axis=1, keepdims=True)
        u = d / (1 + k1 * r2 + k2 * r2**2)
    return u * f + [cx, cy]


@dataclass
class Points:
    """xy[i]: the 2D points (n_i, 2) of final image i (empty when the model lacks it), ids[i]:
    their 3D point ids (-1: none); points: id -> (xyz, rgb, mean reprojection error px, track
    [(final image index, 2D point index), ...])."""

    xy: list[np.ndarray]
    ids: list[np.ndarray]
    points: dict[int, tuple[np.ndarray, np.ndarray, float, list[tuple[int, int]]]] = field(
        default_factory=dict)


def _triangulate(P: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point from (L, 3, 4) projections and (L, 2) pixels."""
    A = np.concatenate([x[:, :1] * P[:, 2] - P[:, 0], x[:, 1:] * P[:, 2] - P[:, 1]])
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    X = np.linalg.svd(A)[2][-1]
    return X[:3] / X[3] if abs(X[3]) > 1e-12 else np.full(3, np.nan)


def _residuals(P: np.ndarray, x: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = P @ np.append(X, 1.0)
    return np.linalg.norm(h[:, :2] / h[:, 2:] - x, axis=1), h[:, 2]


def _fit(P: np.ndarray, x: np.ndarray, use: np.ndarray):
    """(X, inliers, errors) of the point triangulated from the observations `use`."""
    X = _triangulate(P[use], x[use])
    if not np.all(np.isfinite(X)):
        return None, np.zeros(len(x), bool), None
    err, depth = _residuals(P, x, X)
    return X, (err <= MAX_ERROR) & (depth > 0), err


def _robust_point(P: np.ndarray, x: np.ndarray):
    """The point of a track (P (L, 3, 4), x (L, 2)): from all observations when they all agree
    within MAX_ERROR, else from the pair whose point most observations agree with, refitted on
    those (None when fewer than two agree)."""
    X, keep, err = _fit(P, x, np.ones(len(x), bool))
    if X is not None and keep.all():
        return X, keep, err
    best_key, best = None, None
    for a in range(len(x)):
        for b in range(a + 1, len(x)):
            pair = np.zeros(len(x), bool)
            pair[[a, b]] = True
            Xp, inl, e = _fit(P, x, pair)
            if Xp is not None and inl[a] and inl[b]:
                key = (int(inl.sum()), -float(e[inl].mean()))
                if best_key is None or key > best_key:
                    best_key, best = key, inl
    if best is None:
        return None, None, None
    X, keep, err = _fit(P, x, best)
    if X is None or keep.sum() < 2:
        return None, None, None
    return X, keep, err


def triangulate(cams: Cameras, sparse: SparseModel, posed: Sequence[int]) -> Points:
    """Every track of `sparse` re-triangulated with the final cameras of the images `posed`
    (indices into cams whose translation is the reconstruction's); see the module doc."""
    index = {n: k for k, n in enumerate(cams.names)}
    posed_set = {int(k) for k in posed}
    final_of = [index.get(im.name, -1) for im in sparse.images]
    xy = [np.zeros((0, 2)) for _ in range(len(cams))]
    ids = [np.zeros(0, np.int64) for _ in range(len(cams))]
    undist = []
    for pos, im in enumerate(sparse.images):
        undist.append(undistorted(im))
        if final_of[pos] >= 0:
            xy[final_of[pos]] = undist[-1]
            ids[final_of[pos]] = np.full(len(im.xy), -1, np.int64)
    K, Rt = cams.intrinsics(), cams.world_to_cam()[:, :3]
    P_all = K @ Rt
    centres = cams.centres()
    out = Points(xy, ids)
    for pid, (_, rgb, _, track) in sorted(sparse.points.items()):
        obs = [(final_of[a], b, undist[a][b]) for a, b in track if final_of[a] in posed_set]
        if len(obs) < 2:
            continue
        cam_idx = np.array([o[0] for o in obs])
        x = np.array([o[2] for o in obs])
        P = P_all[cam_idx]
        X, keep, err = _robust_point(P, x)
        if X is None:
            continue
        if keep.sum() < 2 or len(set(cam_idx[keep])) < 2:
            continue
        rays = centres[cam_idx[keep]] - X
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        cos = np.clip(rays @ rays.T, -1.0, 1.0)
        if math.degrees(math.acos(cos.min())) < MIN_ANGLE:
            continue
        track_out = [(int(obs[j][0]), int(obs[j][1])) for j in np.flatnonzero(keep)]
        for k, b in track_out:
            out.ids[k][b] = pid
        out.points[pid] = (X, np.asarray(rgb, np.uint8), float(err[keep].mean()), track_out)
    return out


def points3d_text(points: Points) -> str:
    """points3D.txt (COLMAP text; image ids are final image index + 1)."""
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
             f"# Number of points: {len(points.points)}"]
    for pid, (X, rgb, err, track) in sorted(points.points.items()):
        lines.append(f"{pid} " + " ".join(repr(float(v)) for v in X) + " "
                     + " ".join(str(int(c)) for c in rgb) + f" {float(err)!r} "
                     + " ".join(f"{k + 1} {b}" for k, b in track))
    return "\n".join(lines) + "\n"


def colmap_extras(cams: Cameras, source: Path | None, points: bool = True
                  ) -> tuple[list[int] | None, Points | None]:
    """(camera groups, points) for the COLMAP export of a cams.json `source`: its per-image
    camera groups (None for a version-1 file), and, when the geometry's model is kept beside it
    (`sparse_model.sparse_path`) and `points`, its tracks triangulated with the cameras whose
    translation is the reconstruction's (`export.points.triangulate`); else None."""
    from relpose_cli.export.json_io import read_image_fields
    from relpose_cli.inference.sparse_model import read_sparse, sparse_path

    if source is None or not source.is_file():
        return None, None
    fields = read_image_fields(source)
    groups = [fields.get(n, {}).get("camera") for n in cams.names]
    groups = groups if all(g is not None for g in groups) else None
    folder = sparse_path(source)
    if not points or not folder.is_dir():
        return groups, None
    sparse = read_sparse(folder)
    index = {n: k for k, n in enumerate(cams.names)}
    for im in sparse.images:
        k = index.get(im.name)
        if k is None or (im.camera[1], im.camera[2]) != (cams.width[k], cams.height[k]):
            raise RelposeError(f"the geometry's model {folder} does not belong to {source.name} "
                               f"({im.name}); remove it or use --no-points")
    posed = [index[n] for n, f in fields.items()
             if n in index and f.get("translation") == "reconstruction"]
    pts = triangulate(cams, sparse, posed)
    logger.info("%d points from %s, triangulated with %d cameras", len(pts.points), folder,
                len(posed))
    return groups, pts
