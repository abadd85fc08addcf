"""Hybrid pairwise factors from two-view feature geometry.

The learned energy f(R, I_i, I_j) is good at coarse, ambiguity-aware estimates; classical two-view
geometry (SIFT matches + an essential matrix) is precise where the two photos overlap and silent
elsewhere. This module turns confident two-view estimates into factors on SO(3):

    E_ij(R) = f_ij(R) + λ · g_ij(R),   g_ij(R) = κ_ij · (cos ∠(R̂_ijᵀ R) − 1)

a von Mises–Fisher-like bump around the estimated relative rotation R̂_ij (κ grows with the
confidence of the estimate). Pairs whose estimate is not trustworthy get no factor at all, so the
hybrid energy equals the learned one there. The factors plug into the solvers through the scorer
interface (`HybridScorer`) or by adding them to a tabulated energy (`add_factors_to_table`);
`refine_rotations` sharpens a solution below the grid resolution by robust rotation averaging
over the geometric edges.

Conventions: OpenCV cameras, `R_j_from_i = R_j @ R_i.T`; keypoints are found inside each object
box but kept in full-image pixels, so the full image's intrinsics K (3, 3) apply.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from relpose_cli.inference.scorer import TableScorer
from relpose_cli.log import logger

try:  # the documented default field of view lives with the Cameras writer
    from relpose_cli.geometry.cameras import DEFAULT_FOV_DEG
except ImportError:  # pragma: no cover - only while geometry.cameras is being written
    DEFAULT_FOV_DEG = 60.0

GEOMETRY_MODES = ("auto", "off", "only")

# Documented thresholds (set on held-out rendered objects, see bench/hybrid.py).
MIN_INLIERS = 30  # fewer RANSAC + cheirality inliers than this: no factor
MIN_SPREAD = 0.08  # inliers must cover at least this fraction of an 8×8 grid over each box
RATIO = 0.8  # Lowe's ratio test
AMBIGUITY_RATIO = 0.9  # a rival motion explaining this share of the best's inliers ...
AMBIGUITY_DEG = 3.0  # ... with a rotation this far from it becomes a second mode of the factor
AMBIGUOUS_CONFIDENCE = 0.5  # confidence multiplier of a factor with several modes
RANSAC_PX = 1.0  # essential-matrix inlier threshold, pixels of the feature-detection image
WORK_SIZE = 512  # crops are resized so their long side is this many pixels before SIFT
MAX_FEATURES = 2000
SIGMA_MIN_DEG = 2.5  # bump width of a fully confident factor
SIGMA_MAX_DEG = 8.0  # bump width of a barely accepted factor
DEFAULT_WEIGHT = 1.0  # λ, set on validation objects (bench/hybrid.py, see RESULTS.md)
SPREAD_CELLS = 8
_HALF_INLIERS = 60.0  # inliers at which the inlier term of the confidence is 1/2
_FULL_SPREAD = 0.3  # spread at which the spread term of the confidence saturates


# ----------------------------------------------------------------------------- intrinsics


def default_intrinsics(
    width: int, height: int, focal: float | None = None, fov_deg: float = DEFAULT_FOV_DEG
) -> np.ndarray:
    """Pinhole K (3, 3): `focal` pixels, else the default field of view across the long side.

    The principal point is the image centre (W/2, H/2) in pixel-centre-at-0.5 coordinates, which
    are also OpenCV's keypoint coordinates up to that half-pixel convention.
    """
    if focal is None:
        focal = 0.5 * max(width, height) / math.tan(math.radians(fov_deg) / 2)
    return np.array(
        [[focal, 0.0, width / 2.0], [0.0, focal, height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float64
    )


def focal_from_exif(exif: Mapping[int, object] | None, width: int, height: int) -> float | None:
    """Focal length in pixels from EXIF `FocalLengthIn35mmFilm` (tag 41989), else None.

    The 35 mm equivalent is defined on the diagonal (43.27 mm for a 36×24 mm frame), which makes
    the conversion independent of the EXIF orientation. `exif` is e.g. `PIL.Image.getexif()`
    merged with its Exif IFD (`getexif().get_ifd(0x8769)`).
    """
    if not exif:
        return None
    value = exif.get(41989)
    try:
        f35 = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    if not math.isfinite(f35) or f35 <= 0:
        return None
    return f35 * math.hypot(width, height) / math.hypot(36.0, 24.0)


# ----------------------------------------------------------------------------- features


@dataclass
class Features:
    """SIFT features of one image, found inside its object box.

    keypoints (M, 2) float64 full-image pixels (top-left pixel centre at (0.5, 0.5));
    descriptors (M, 128) float32; box (4,) the clipped (x1, y1, x2, y2) used; scale =
    detection-image pixels per full-image pixel.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    box: np.ndarray
    scale: float


def _clip_box(box: Sequence[float] | None, width: int, height: int) -> np.ndarray:
    if box is None:
        return np.array([0.0, 0.0, width, height])
    x1, y1, x2, y2 = (float(v) for v in box)
    clipped = np.array([max(0.0, x1), max(0.0, y1), min(float(width), x2), min(float(height), y2)])
    if clipped[2] - clipped[0] < 8 or clipped[3] - clipped[1] < 8:
        raise RelposeError(f"box {list(box)} leaves no image area inside {width}x{height}")
    return clipped


def detect_features(
    image: np.ndarray,
    box: Sequence[float] | None = None,
    max_features: int = MAX_FEATURES,
    work_size: int = WORK_SIZE,
) -> Features:
    """SIFT keypoints and descriptors inside `box` of an (H, W, 3) uint8 RGB image.

    The box region is resized to a long side of `work_size` (large photos are slow and their
    fine texture is rarely repeatable across views); keypoints are mapped back to full-image
    pixels.
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise RelposeError(f"expected an (H, W, 3) uint8 image, got {image.shape} {image.dtype}")
    height, width = image.shape[:2]
    clipped = _clip_box(box, width, height)
    x1, y1, x2, y2 = clipped
    ix1, iy1 = int(math.floor(x1)), int(math.floor(y1))
    ix2, iy2 = int(math.ceil(x2)), int(math.ceil(y2))
    gray = cv2.cvtColor(np.ascontiguousarray(image[iy1:iy2, ix1:ix2]), cv2.COLOR_RGB2GRAY)
    scale = work_size / max(gray.shape)
    if abs(scale - 1.0) > 1e-3:
        interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
        gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=interp)
    sift = cv2.SIFT_create(nfeatures=max_features)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32), clipped, scale)
    pts = np.array([kp.pt for kp in kps], dtype=np.float64)
    # OpenCV pixel centres are integers; the package (COLMAP) puts the top-left pixel centre at
    # (0.5, 0.5), matching K's principal point (W/2, H/2).
    pts = (pts + 0.5) / scale + np.array([ix1, iy1])
    return Features(pts, desc.astype(np.float32), clipped, scale)


def match_features(a: Features, b: Features, ratio: float = RATIO) -> np.ndarray:
    """Mutual nearest neighbours passing Lowe's ratio test -> (K, 2) int indices into (a, b).

    Descriptors are compared by L2 distance after normalisation (one matrix product per pair).
    """
    if len(a.descriptors) < 2 or len(b.descriptors) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    da = torch.nn.functional.normalize(torch.from_numpy(a.descriptors), dim=1)
    db = torch.nn.functional.normalize(torch.from_numpy(b.descriptors), dim=1)
    sim = da @ db.T  # (Ma, Mb) cosine similarity; squared distance = 2 - 2 sim
    top, first = sim.topk(2, dim=1)
    dist = (2.0 - 2.0 * top).clamp_min(0.0).sqrt()
    rows = torch.arange(len(da))
    mutual = sim.argmax(dim=0)[first[:, 0]] == rows
    keep = (mutual & (dist[:, 0] < ratio * dist[:, 1])).numpy()
    rows, first = rows.numpy(), first[:, 0].numpy()
    return np.stack([rows[keep], first[keep]], 1).astype(np.int64)


# ----------------------------------------------------------------------------- two-view pose


@dataclass
class Factor:
    """A two-view estimate of R_j_from_i (3, 3) float64 and how far to trust it.

    inliers: matches passing RANSAC and the cheirality check; spread: the smaller fraction of
    8×8 box cells holding an inlier, over the two images; confidence in (0, 1]; kappa: the
    concentration of the bump g (1/σ² in radians⁻²). modes (M, 3, 3), M ≥ 1, modes[0] = R:
    rotations of rival motions that explain nearly as many matches (mostly the two-fold
    ambiguity of a dominant plane); g then has one equal bump at each, and the learned energy
    or the other edges decide.
    """

    R: np.ndarray
    inliers: int
    spread: float
    confidence: float
    kappa: float
    modes: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.R = np.asarray(self.R, np.float64)
        self.modes = self.R[None].copy() if self.modes is None else np.asarray(self.modes)

    def reversed(self) -> Factor:
        """The same factor for the pair (j, i): R̂_ji = R̂_ijᵀ."""
        return Factor(self.R.T.copy(), self.inliers, self.spread, self.confidence, self.kappa,
                      self.modes.transpose(0, 2, 1).copy())  # fmt: skip


def confidence_from_support(inliers: int, spread: float) -> float:
    """Confidence in (0, 1] growing with the inlier count and their spread over the boxes."""
    inlier_term = inliers / (inliers + _HALF_INLIERS)
    spread_term = min(1.0, spread / _FULL_SPREAD)
    return float(min(1.0, 1.5 * inlier_term * spread_term))


def kappa_from_confidence(confidence: float) -> float:
    """Concentration 1/σ² with σ shrinking linearly from SIGMA_MAX_DEG to SIGMA_MIN_DEG."""
    sigma = SIGMA_MAX_DEG - (SIGMA_MAX_DEG - SIGMA_MIN_DEG) * float(np.clip(confidence, 0, 1))
    return 1.0 / math.radians(sigma) ** 2


def _spread(points: np.ndarray, box: np.ndarray, cells: int = SPREAD_CELLS) -> float:
    """Fraction of a cells×cells grid over `box` holding at least one of `points` (K, 2)."""
    if len(points) == 0:
        return 0.0
    size = np.maximum(box[2:] - box[:2], 1e-9)
    cell = np.clip(((points - box[:2]) / size * cells).astype(int), 0, cells - 1)
    return len(np.unique(cell[:, 1] * cells + cell[:, 0])) / cells**2


def _normalise(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (K, 2) -> normalised image coordinates (K, 2) with intrinsics K (3, 3)."""
    homog = np.concatenate([points, np.ones((len(points), 1))], 1)
    return (homog @ np.linalg.inv(K).T)[:, :2]


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _support(R: np.ndarray, t: np.ndarray, a: np.ndarray, b: np.ndarray, thr: float) -> np.ndarray:
    """(K,) bool: matches (normalised a, b (K, 2)) explained by the motion x_b = R x_a + t.

    A match counts when its Sampson distance to E = [t]×R is below `thr` and its triangulated
    point lies in front of both cameras (the cheirality check).
    """
    t = t.ravel() / max(np.linalg.norm(t), 1e-12)
    E = _skew(t) @ R
    ah = np.concatenate([a, np.ones((len(a), 1))], 1)
    bh = np.concatenate([b, np.ones((len(b), 1))], 1)
    Ea, Etb = ah @ E.T, bh @ E
    num = (bh * Ea).sum(1) ** 2
    den = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2
    explained = num < thr**2 * np.maximum(den, 1e-18)
    X = cv2.triangulatePoints(np.eye(3, 4), np.concatenate([R, t[:, None]], 1), a.T, b.T)
    X = X[:3] / np.where(np.abs(X[3]) < 1e-12, 1e-12, X[3])
    in_front = (X[2] > 0) & ((R @ X)[2] + t[2] > 0)
    return explained & in_front


def _candidate_motions(
    a: np.ndarray, b: np.ndarray, thr: float
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Motion hypotheses (R, t) for normalised matches a -> b (K, 2).

    The essential matrix alone is unreliable when most matches lie on one plane (a box face, a
    book cover): the 5-point solutions are then two-fold ambiguous and RANSAC often settles on
    the wrong one. As in COLMAP's two-view geometry we also fit a homography and add its
    decompositions; `_support` then picks among all hypotheses.
    """
    candidates: list[tuple[np.ndarray, np.ndarray]] = []
    if len(a) < 8:
        return candidates
    E, mask = cv2.findEssentialMat(
        a, b, np.eye(3), method=cv2.USAC_ACCURATE, prob=0.999, threshold=thr
    )
    if E is not None and mask is not None:
        for k in range(E.shape[0] // 3):
            _, R, t, _ = cv2.recoverPose(E[3 * k : 3 * k + 3], a, b, np.eye(3), mask=mask.copy())
            candidates.append((R, t))
    H, _ = cv2.findHomography(a, b, cv2.USAC_ACCURATE, thr)
    if H is not None:
        _, Rs, ts, _ = cv2.decomposeHomographyMat(H, np.eye(3))
        candidates += [(R, t) for R, t in zip(Rs, ts, strict=True) if np.linalg.norm(t) > 1e-9]
    return candidates


def _angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    cos = (np.trace(R1.T @ R2) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))


def relative_pose(
    feat_i: Features,
    feat_j: Features,
    K_i: np.ndarray,
    K_j: np.ndarray,
    min_inliers: int = MIN_INLIERS,
    min_spread: float = MIN_SPREAD,
    ratio: float = RATIO,
    ransac_px: float = RANSAC_PX,
    seed: int = 0,
) -> Factor | None:
    """Two-view relative rotation of the pair (i, j) -> Factor on R_j_from_i, or None.

    Essential-matrix and homography RANSAC (USAC) propose motions; the one explaining the most
    matches with positive depths wins. cv2.recoverPose returns (R, t) with x_j = R x_i + t for
    points in camera coordinates, i.e. R = R_j_from_i. Points are normalised by each image's own
    K, so the images may differ in size and focal; the RANSAC threshold is `ransac_px` pixels of
    the feature-detection images, converted to normalised units. Returns None when the estimate
    is not trustworthy (too few inliers, too little spread). Rival motions with a different
    rotation explaining nearly as many matches (AMBIGUITY_RATIO) become extra modes.
    """
    matches = match_features(feat_i, feat_j, ratio)
    if len(matches) < max(min_inliers, 5):
        return None
    pts_i = feat_i.keypoints[matches[:, 0]]
    pts_j = feat_j.keypoints[matches[:, 1]]
    n_i, n_j = _normalise(pts_i, K_i), _normalise(pts_j, K_j)
    focal_px = 0.25 * (
        K_i[0, 0] * feat_i.scale + K_i[1, 1] * feat_i.scale
        + K_j[0, 0] * feat_j.scale + K_j[1, 1] * feat_j.scale
    )  # fmt: skip
    thr = ransac_px / focal_px
    cv2.setRNGSeed(seed)
    candidates = _candidate_motions(n_i, n_j, thr)
    if not candidates:
        return None
    masks = [_support(R, t, n_i, n_j, thr) for R, t in candidates]
    counts = np.array([int(m.sum()) for m in masks])
    best = int(counts.argmax())
    inliers = int(counts[best])
    if inliers < min_inliers:
        return None
    modes = [np.asarray(candidates[best][0], np.float64)]
    for k in np.argsort(-counts, kind="stable"):
        R = np.asarray(candidates[k][0], np.float64)
        if counts[k] >= AMBIGUITY_RATIO * inliers and all(
            _angle_deg(R, m) > AMBIGUITY_DEG for m in modes
        ):
            modes.append(R)
    inlier = masks[best]
    spread = min(_spread(pts_i[inlier], feat_i.box), _spread(pts_j[inlier], feat_j.box))
    if spread < min_spread:
        return None
    confidence = confidence_from_support(inliers, spread)
    if len(modes) > 1:
        confidence *= AMBIGUOUS_CONFIDENCE
    return Factor(modes[0], inliers, spread, confidence, kappa_from_confidence(confidence),
                  np.stack(modes))  # fmt: skip


def estimate_factors(
    images: Sequence[np.ndarray],
    boxes: Sequence[Sequence[float] | None] | np.ndarray | None,
    Ks: Sequence[np.ndarray] | np.ndarray,
    min_inliers: int = MIN_INLIERS,
    min_spread: float = MIN_SPREAD,
    max_features: int = MAX_FEATURES,
    progress: Callable[[int, int], None] | None = None,
) -> dict[tuple[int, int], Factor]:
    """Two-view factors for all pairs i < j of N full images (H, W, 3) uint8 RGB.

    boxes: N (x1, y1, x2, y2) object boxes in full-image pixels (None = whole image); Ks: (N, 3, 3)
    intrinsics of the full images. Features are computed once per image, then every pair is
    matched. Returns {(i, j): Factor on R_j_from_i} for the pairs that passed the thresholds.
    `progress(done, total)` is called after each pair.
    """
    n = len(images)
    if boxes is None:
        boxes = [None] * n
    if len(boxes) != n or len(Ks) != n:
        raise RelposeError(f"need one box and one K per image: {n} images, {len(boxes)} boxes, "
                           f"{len(Ks)} intrinsics")  # fmt: skip
    # OpenCV's SIFT runs on one core and releases the GIL: one thread per core halves this step
    with ThreadPoolExecutor(max_workers=max(1, min(n, os.cpu_count() or 1))) as pool:
        feats = list(pool.map(detect_features, images, boxes, [max_features] * n))
    Ks = [np.asarray(K, np.float64) for K in Ks]
    factors: dict[tuple[int, int], Factor] = {}
    total, done = n * (n - 1) // 2, 0
    for i in range(n):
        for j in range(i + 1, n):
            factor = relative_pose(feats[i], feats[j], Ks[i], Ks[j], min_inliers, min_spread)
            if factor is not None:
                factors[(i, j)] = factor
            done += 1
            if progress is not None:
                progress(done, total)
    logger.info("two-view geometry: %d of %d pairs gave a factor", len(factors), total)
    return factors


# ----------------------------------------------------------------------------- factors on SO(3)


def _factor_for(factors: Mapping[tuple[int, int], Factor], i: int, j: int) -> Factor | None:
    """The factor on R_j_from_i, whichever orientation of the pair it was stored under."""
    if (i, j) in factors:
        return factors[(i, j)]
    if (j, i) in factors:
        return factors[(j, i)].reversed()
    return None


def factor_energy(factor: Factor, R_j_from_i: Tensor) -> Tensor:
    """g(R) = κ (max_m cos ∠(R̂_mᵀR) − 1) for (..., 3, 3) candidates -> (...).

    0 at R̂ (and at every mode of an ambiguous factor), < 0 elsewhere.
    """
    modes = torch.as_tensor(factor.modes, dtype=R_j_from_i.dtype, device=R_j_from_i.device)
    flat = R_j_from_i.reshape(-1, 1, 3, 3)
    trace = (modes[None] * flat).sum((-1, -2)).amax(-1)  # max_m tr(R̂_mᵀR)
    cos = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0)
    return (factor.kappa * (cos - 1.0)).reshape(R_j_from_i.shape[:-2])


class HybridScorer:
    """Scorer adding λ·g_ij to a base scorer's energies for pairs with a geometric factor.

    factors: {(i, j): Factor on R_j_from_i}; the reverse pair uses R̂_ijᵀ. Pairs without a
    factor return exactly the base energies. Whatever the solvers look for on the base is
    mirrored: a batched `score_pairs`, a tabulated `grid`/`energies` (with the factors added,
    so the MST and the table-based steps see them) and a `coarse` table scorer (wrapped too).
    Other attributes (`table`, `evaluations`, ...) are read from the base.
    """

    def __init__(
        self, base, factors: Mapping[tuple[int, int], Factor], weight: float = DEFAULT_WEIGHT
    ) -> None:
        self.base = base
        self.factors = dict(factors)
        self.weight = float(weight)
        self.n = base.n
        grid, energies = getattr(base, "grid", None), getattr(base, "energies", None)
        if isinstance(grid, Tensor) and isinstance(energies, Tensor):
            self.grid = grid
            self.energies = add_factors_to_table(grid, energies, self.factors, self.weight)
        coarse = getattr(base, "coarse", None)
        if coarse is not None:
            self.coarse = coarse if coarse is base else HybridScorer(coarse, factors, weight)

    def __getattr__(self, name: str):
        if name == "base":  # not set yet (e.g. during unpickling)
            raise AttributeError(name)
        return getattr(self.base, name)

    def _bumps(self, pairs: Sequence[tuple[int, int]], R: Tensor) -> tuple[list[int], Tensor]:
        """Rows of `pairs` with a factor and λ·g for them, (K, Q), for R (P, Q, 3, 3)."""
        rows, bumps = [], []
        for p, (i, j) in enumerate(pairs):
            factor = _factor_for(self.factors, i, j)
            if factor is not None:
                rows.append(p)
                bumps.append(self.weight * factor_energy(factor, R[p]))
        return rows, torch.stack(bumps) if bumps else R.new_zeros(0)

    def score(self, i: int, j: int, R_j_from_i: Tensor) -> Tensor:
        energies = self.base.score(i, j, R_j_from_i)
        factor = _factor_for(self.factors, i, j)
        if factor is None or self.weight == 0.0:
            return energies
        bump = factor_energy(factor, R_j_from_i)
        return energies + self.weight * bump.to(energies.dtype)

    def score_pairs(self, pairs: Sequence[tuple[int, int]], R: Tensor) -> Tensor:
        """Energies (P, Q) of R (P, Q, 3, 3) for ordered `pairs` (P)."""
        batched = getattr(self.base, "score_pairs", None)
        if batched is not None:
            energies = batched(list(pairs), R)
        else:
            energies = torch.stack([self.base.score(i, j, R[p]) for p, (i, j) in enumerate(pairs)])
        if self.weight == 0.0:
            return energies
        rows, bumps = self._bumps(pairs, R)
        if not rows:
            return energies
        out = energies.clone()
        out[rows] = out[rows] + bumps.to(out.dtype)
        return out


class ZeroScorer:
    """Scorer with the same energy for every rotation: the base of `--geometry only`."""

    def __init__(self, n: int) -> None:
        self.n = n

    def score(self, i: int, j: int, R_j_from_i: Tensor) -> Tensor:
        return torch.zeros(R_j_from_i.shape[:-2], dtype=R_j_from_i.dtype)


def geometry_only_scorer(
    n: int, grid: Tensor, factors: Mapping[tuple[int, int], Factor], weight: float = DEFAULT_WEIGHT
) -> HybridScorer:
    """`--geometry only`: factors on a flat table over `grid` (G, 3, 3); no model needed."""
    flat = TableScorer(grid, torch.zeros(n, n, grid.shape[0], dtype=torch.float32))
    return HybridScorer(flat, factors, weight)


def add_factors_to_table(
    grid: Tensor,
    energies: Tensor,
    factors: Mapping[tuple[int, int], Factor],
    weight: float = DEFAULT_WEIGHT,
) -> Tensor:
    """Tabulated energies (N, N, G) on `grid` (G, 3, 3) plus λ·g for both orders of each factor.

    Returns a new tensor; the input is not modified. energies[i, j, g] scores grid[g] as
    R_j_from_i, so the pair (j, i) gets the bump around R̂_ijᵀ.
    """
    out = energies.clone()
    if weight == 0.0:
        return out
    grid = grid.to(torch.float64)
    for (i, j), factor in factors.items():
        out[i, j] += (weight * factor_energy(factor, grid)).to(out.dtype)
        out[j, i] += (weight * factor_energy(factor.reversed(), grid)).to(out.dtype)
    return out


def hybrid_energies(
    table_grid: Tensor,
    energies: Tensor | None,
    factors: Mapping[tuple[int, int], Factor],
    weight: float = DEFAULT_WEIGHT,
    mode: str = "auto",
    n: int | None = None,
) -> Tensor:
    """Energies (N, N, G) for a `--geometry` mode: "off" learned only, "auto" learned + λ·g,
    "only" λ·g alone (learned energies replaced by zeros; pairs without a factor are flat).

    `energies` may be None in mode "only" when `n` is given (no model needed).
    """
    mode = check_mode(mode)
    if mode == "off":
        if energies is None:
            raise RelposeError("--geometry off needs learned energies")
        return energies
    if mode == "only":
        if energies is None:
            if n is None:
                raise ValueError("hybrid_energies(mode='only') needs energies or n")
            zeros = torch.zeros(n, n, table_grid.shape[0], dtype=torch.float32)
        else:
            zeros = torch.zeros_like(energies)
        return add_factors_to_table(table_grid, zeros, factors, weight)
    if energies is None:
        raise RelposeError("--geometry auto needs learned energies")
    return add_factors_to_table(table_grid, energies, factors, weight)


def check_mode(mode: str) -> str:
    """Validate a `--geometry` value (auto | off | only)."""
    if mode not in GEOMETRY_MODES:
        raise RelposeError(f"--geometry must be one of {', '.join(GEOMETRY_MODES)}, got {mode!r}")
    return mode


# ----------------------------------------------------------------------------- refinement


def _nearest(candidates: Tensor, R: Tensor) -> Tensor:
    """The candidate (M, 3, 3) nearest R (3, 3) (largest trace of RᵀC)."""
    return candidates[(candidates * R).sum((-1, -2)).argmax()]


def refine_rotations(
    R: Tensor,
    factors: Mapping[tuple[int, int], Factor],
    iterations: int = 10,
    min_edges: int = 2,
    max_residual_deg: float = 20.0,
) -> Tensor:
    """Robust (L1, Weiszfeld) rotation averaging over geometric edges; camera 0 stays fixed.

    R (N, 3, 3) R_cam_from_world, typically the coordinate-ascent answer on a grid. Each sweep
    moves every camera k > 0 with at least `min_edges` edges agreeing with the current solution
    within `max_residual_deg` to the confidence-weighted geodesic L1 median of the estimates
    R̂_ik R_i (and R̂_kjᵀ R_j) proposed by its neighbours. Edges far from the current solution are
    treated as outliers (the learned solution decides between modes; geometry only sharpens).
    Returns a new (N, 3, 3) tensor of the input's dtype.
    """
    out = R.detach().to(torch.float64).clone()
    n = out.shape[0]
    edges: list[list[tuple[int, Tensor, float]]] = [[] for _ in range(n)]
    for (i, j), f in factors.items():
        modes = torch.as_tensor(f.modes, dtype=torch.float64)
        edges[j].append((i, modes, f.confidence))  # R_j ≈ R̂_ij R_i
        edges[i].append((j, modes.mT, f.confidence))  # R_i ≈ R̂_ijᵀ R_j
    max_res = math.radians(max_residual_deg)
    for _ in range(iterations):
        moved = 0.0
        for k in range(1, n):
            if len(edges[k]) < min_edges:
                continue
            # each edge proposes R̂ R_other; an ambiguous edge its mode nearest the current R_k
            proposals = torch.stack(
                [_nearest(modes @ out[o], out[k]) for o, modes, _ in edges[k]]
            )  # (E, 3, 3)
            conf = torch.tensor([c for _, _, c in edges[k]], dtype=torch.float64)
            v = matrix_to_axis_angle(proposals @ out[k].T)  # residuals in the tangent at R_k
            norm = v.norm(dim=-1)
            keep = norm < max_res
            if int(keep.sum()) < min_edges:
                continue
            w = conf[keep] / norm[keep].clamp_min(1e-4)
            step = (w[:, None] * v[keep]).sum(0) / w.sum()
            out[k] = axis_angle_to_matrix(step) @ out[k]
            moved = max(moved, float(step.norm()))
        if moved < 1e-7:
            break
    return out.to(R.dtype)
