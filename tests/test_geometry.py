"""Two-view geometric factors: estimator, SO(3) bumps, hybrid scorer, refinement."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.rotations import (
    axis_angle_to_matrix,
    geodesic_distance,
    look_at,
    random_rotations,
)
from relpose_cli.inference import geometry as geo
from relpose_cli.inference.scorer import TableScorer

BACKGROUND = 40


def _texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Multi-scale coloured noise: plenty of repeatable SIFT blobs."""
    img = np.zeros((size, size, 3), np.float32)
    for s in (1, 2, 4, 8):
        noise = rng.normal(size=(size // s + 1, size // s + 1, 3)).astype(np.float32)
        img += cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC) * math.sqrt(s)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 255).astype(np.uint8)


def _render_cube(R: np.ndarray, t: np.ndarray, K: np.ndarray, hw: tuple[int, int],
                 textures: np.ndarray) -> np.ndarray:  # fmt: skip
    """A textured unit cube at the origin seen by camera (R, t, K): one homography per face.

    K uses the package's pixel convention (top-left pixel centre at (0.5, 0.5)); OpenCV warps use
    integer pixel centres, hence the half-pixel shift. Back faces are culled; a convex cube needs
    no depth test.
    """
    h, w = hw
    out = np.full((h, w, 3), BACKGROUND, np.uint8)
    centre = -R.T @ t
    size = textures.shape[1]
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    face = 0
    for axis in range(3):
        for sign in (1.0, -1.0):
            normal = np.zeros(3)
            normal[axis] = sign
            e1 = np.zeros(3)
            e1[(axis + 1) % 3] = 1.0
            e2 = np.cross(normal, e1)
            if normal @ (centre - 0.5 * normal) > 0:
                corner = 0.5 * (normal - e1 - e2)
                H = K_cv @ np.column_stack([R @ e1 / size, R @ e2 / size, R @ corner + t])
                warped = cv2.warpPerspective(textures[face], H, (w, h), flags=cv2.INTER_LINEAR)
                inside = cv2.warpPerspective(np.ones((size, size), np.uint8), H, (w, h),
                                             flags=cv2.INTER_NEAREST)  # fmt: skip
                out[inside > 0] = warped[inside > 0]
            face += 1
    return out


def _orbit(azimuths_deg, elevation_deg=25.0, distance=3.0, target=(0.3, 0.2, 0.0)):
    """Cameras on a turntable orbit looking at `target` (off the object: off-centre crops)."""
    az = np.radians(np.asarray(azimuths_deg, float))
    el = math.radians(elevation_deg)
    centres = distance * np.stack(
        [math.cos(el) * np.cos(az), math.cos(el) * np.sin(az), np.full_like(az, math.sin(el))], -1
    )
    target_t = torch.tensor(target, dtype=torch.float64).expand(len(az), 3)
    R = look_at(torch.tensor(centres), target_t).numpy()
    t = -np.einsum("nij,nj->ni", R, centres)
    return R, t


def _scene(azimuths, seed=0, **kw):
    rng = np.random.default_rng(seed)
    textures = np.stack([_texture(rng) for _ in range(6)])
    K = geo.default_intrinsics(480, 360, focal=420.0)
    R, t = _orbit(azimuths, **kw)
    images = [_render_cube(R[k], t[k], K, (360, 480), textures) for k in range(len(R))]
    boxes = []
    for im in images:
        ys, xs = np.nonzero((im != BACKGROUND).any(-1))
        boxes.append([xs.min() - 6.0, ys.min() - 6.0, xs.max() + 7.0, ys.max() + 7.0])
    return images, boxes, [K] * len(images), R


def _deg(A, B) -> float:
    return math.degrees(float(geodesic_distance(torch.as_tensor(A), torch.as_tensor(B))))


def test_recovers_known_relative_rotation():
    images, boxes, Ks, R = _scene([0, 20, 40])
    factors = geo.estimate_factors(images, boxes, Ks)
    assert (0, 1) in factors and (1, 2) in factors
    for (i, j), f in factors.items():
        assert _deg(f.R, R[j] @ R[i].T) < 2.0, (i, j)
        assert f.inliers >= geo.MIN_INLIERS and 0 < f.confidence <= 1
        assert f.kappa >= 1 / math.radians(geo.SIGMA_MAX_DEG) ** 2 - 1e-6


def test_keypoints_are_full_image_pixels():
    images, boxes, _, _ = _scene([0])
    feats = geo.detect_features(images[0], boxes[0])
    x1, y1, x2, y2 = boxes[0]
    assert len(feats.keypoints) > 100
    assert (feats.keypoints[:, 0] >= x1).all() and (feats.keypoints[:, 0] <= x2).all()
    assert (feats.keypoints[:, 1] >= y1).all() and (feats.keypoints[:, 1] <= y2).all()


def test_refuses_pairs_without_overlap():
    # three views 120° apart (only a steeply foreshortened top face in common)
    images, boxes, Ks, _ = _scene([0, 120, 240])
    assert geo.estimate_factors(images, boxes, Ks) == {}
    # level cameras 180° apart see disjoint faces
    images, boxes, Ks, _ = _scene([45, 225], elevation_deg=0.0)
    assert geo.estimate_factors(images, boxes, Ks) == {}
    # unrelated objects (different textures), similar views
    a = _scene([0], seed=1)
    b = _scene([10], seed=2)
    assert geo.estimate_factors(a[0] + b[0], a[1] + b[1], a[2] + b[2]) == {}


def _factor(R, confidence=1.0) -> geo.Factor:
    R = np.asarray(R, np.float64)
    return geo.Factor(R, 100, 0.5, confidence, geo.kappa_from_confidence(confidence))


def test_factor_peaks_at_estimate():
    gen = torch.Generator().manual_seed(0)
    R_hat = random_rotations(1, gen, torch.float64)[0]
    f = _factor(R_hat.numpy())
    cands = torch.cat([R_hat[None], random_rotations(500, gen, torch.float64)])
    g = geo.factor_energy(f, cands)
    assert g.shape == (501,)
    assert int(g.argmax()) == 0 and abs(float(g[0])) < 1e-9 and (g[1:] < 0).all()
    # a more confident factor is more concentrated
    near = (axis_angle_to_matrix(torch.tensor([0.0, 0.0, math.radians(5)], dtype=torch.float64))
            @ R_hat)  # fmt: skip
    weak = float(geo.factor_energy(_factor(R_hat.numpy(), 0.1), near[None]))
    assert float(geo.factor_energy(f, near[None])) < weak < 0


def test_hybrid_without_factors_is_the_base():
    gen = torch.Generator().manual_seed(1)
    grid = random_rotations(64, gen)
    base = TableScorer(grid, torch.randn(4, 4, 64, generator=gen))
    hybrid = geo.HybridScorer(base, {}, weight=3.0)
    R = random_rotations(10, gen)
    for i, j in [(0, 1), (2, 1), (3, 0)]:
        assert torch.equal(hybrid.score(i, j, R), base.score(i, j, R))
    assert torch.equal(geo.add_factors_to_table(grid, base.energies, {}, 3.0), base.energies)
    assert torch.equal(geo.hybrid_energies(grid, base.energies, {}, 3.0, "auto"), base.energies)


def test_hybrid_scores_both_orders_and_matches_table():
    gen = torch.Generator().manual_seed(2)
    grid = random_rotations(256, gen, torch.float64)
    energies = torch.randn(3, 3, 256, generator=gen, dtype=torch.float64)
    R_hat = grid[17]
    factors = {(0, 2): _factor(R_hat.numpy())}
    base = TableScorer(grid, energies)
    hybrid = geo.HybridScorer(base, factors, weight=5.0)
    table = geo.add_factors_to_table(grid, energies, factors, weight=5.0)
    assert torch.allclose(hybrid.score(0, 2, grid), table[0, 2])
    assert torch.allclose(hybrid.score(2, 0, grid), table[2, 0])
    assert torch.equal(table[0, 1], energies[0, 1])
    # the reverse pair peaks at R̂ᵀ
    reverse = hybrid.score(2, 0, R_hat.T[None]) - base.score(2, 0, R_hat.T[None])
    assert abs(float(reverse)) < 1e-9
    # geometry only: flat where there is no factor, peaked at R̂ where there is
    only = geo.hybrid_energies(grid, energies, factors, 1.0, "only")
    assert torch.equal(only[0, 1], torch.zeros(256, dtype=torch.float64))
    assert int(only[0, 2].argmax()) == 17
    assert int(geo.hybrid_energies(grid, None, factors, 1.0, "only", n=3)[0, 2].argmax()) == 17
    assert torch.equal(geo.hybrid_energies(grid, energies, factors, 1.0, "off"), energies)
    with pytest.raises(RelposeError):
        geo.hybrid_energies(grid, energies, factors, 1.0, "sometimes")


def test_refine_rotations_sharpens_and_ignores_outliers():
    gen = torch.Generator().manual_seed(3)
    n = 6
    truth = random_rotations(n, gen, torch.float64)
    truth = truth @ truth[0].T  # gauge: camera 0 = I
    factors = {}
    for i in range(n):
        for j in range(i + 1, n):
            noise = axis_angle_to_matrix(torch.randn(3, generator=gen, dtype=torch.float64) * 0.003)
            factors[(i, j)] = _factor((noise @ truth[j] @ truth[i].T).numpy())
    factors[(1, 4)] = _factor(random_rotations(1, gen, torch.float64)[0].numpy())  # an outlier
    jitter = axis_angle_to_matrix(torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.06)
    init = jitter @ truth
    init[0] = torch.eye(3, dtype=torch.float64)
    refined = geo.refine_rotations(init, factors, iterations=20)
    assert torch.equal(refined[0], init[0])
    before = torch.rad2deg(geodesic_distance(init, truth)).max()
    after = torch.rad2deg(geodesic_distance(refined, truth)).max()
    assert before > 3.0 and after < 0.5
    # a camera with no edges does not move
    assert torch.equal(geo.refine_rotations(init, {}, 5), init)


def test_intrinsics_and_exif():
    K = geo.default_intrinsics(640, 480)
    assert K[0, 2] == 320 and K[1, 2] == 240
    assert math.isclose(2 * math.degrees(math.atan(320 / K[0, 0])), geo.DEFAULT_FOV_DEG)
    f = geo.focal_from_exif({41989: 35}, 4000, 3000)
    assert math.isclose(f, 35 * 5000 / math.hypot(36, 24))
    assert geo.focal_from_exif({}, 10, 10) is None
    assert geo.focal_from_exif({41989: 0}, 10, 10) is None


def test_solvers_use_the_hybrid_table_unchanged():
    from relpose_cli.inference.solvers import coordinate_ascent, mst

    gen = torch.Generator().manual_seed(4)
    n = 4
    truth = random_rotations(n, gen, torch.float64)
    truth = truth @ truth[0].T
    grid = random_rotations(2000, gen, torch.float64)
    factors = {(i, i + 1): _factor((truth[i + 1] @ truth[i].T).numpy()) for i in range(n - 1)}
    hybrid = geo.geometry_only_scorer(n, grid, factors, weight=1.0)
    pairs = [(0, 1), (1, 0), (0, 2)]
    R = random_rotations(15, gen, torch.float64).reshape(3, 5, 3, 3)
    batched = hybrid.score_pairs(pairs, R)
    assert torch.allclose(batched, torch.stack([hybrid.score(i, j, R[p])
                                                for p, (i, j) in enumerate(pairs)]))  # fmt: skip
    init = mst(hybrid).rotations
    solved = coordinate_ascent(hybrid, init, gen).rotations
    refined = geo.refine_rotations(solved, factors, min_edges=1)
    errors = torch.rad2deg(geodesic_distance(refined[1:] @ refined[:1].mT, truth[1:]))
    assert errors.max() < 1.0


def test_ambiguous_factor_has_a_bump_at_each_mode():
    gen = torch.Generator().manual_seed(5)
    modes = random_rotations(2, gen, torch.float64)
    f = geo.Factor(modes[0].numpy(), 80, 0.4, 0.5, 100.0, modes.numpy())
    g = geo.factor_energy(f, torch.cat([modes, random_rotations(50, gen, torch.float64)]))
    assert torch.allclose(g[:2], torch.zeros(2, dtype=torch.float64)) and (g[2:] < 0).all()
    back = geo.factor_energy(f.reversed(), modes.mT)
    assert torch.allclose(back, torch.zeros(2, dtype=torch.float64))
    # refinement follows the mode nearest the current solution
    truth = torch.stack([torch.eye(3, dtype=torch.float64), modes[1]])
    refined = geo.refine_rotations(truth.clone(), {(0, 1): f}, min_edges=1)
    assert torch.rad2deg(geodesic_distance(refined[1], modes[1])) < 1e-6
