"""Cameras: centres, object-facing construction, OpenGL / PyTorch3D conversions."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.cameras import (
    DEFAULT_FOV_DEG,
    Cameras,
    default_focal,
    opencv_from_pytorch3d,
    opencv_to_opengl_c2w,
    opengl_c2w_to_opencv,
    pytorch3d_from_opencv,
)


def _rots(n: int, seed: int = 0) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


def test_object_facing_centres_on_optical_axis():
    R = _rots(5)
    cams = Cameras.object_facing([f"{i}.jpg" for i in range(5)], R, [640] * 5, [480] * 5,
                                 distance=2.5)
    C = cams.centres()
    # every camera is at distance d and its optical axis passes through the origin
    assert np.allclose(np.linalg.norm(C, axis=1), 2.5)
    assert np.allclose(C + 2.5 * cams.viewing_directions(), 0.0, atol=1e-12)
    # the origin projects to the principal point
    x = np.einsum("nij,j->ni", cams.R, np.zeros(3)) + cams.t
    assert np.allclose(x[:, :2], 0) and np.all(x[:, 2] > 0)
    assert cams.R.dtype == np.float64 and np.all(cams.confidence == 1.0)


def test_object_facing_accepts_torch_and_default_focal():
    R = torch.from_numpy(_rots(2)).float()
    cams = Cameras.object_facing(["a", "b"], R, [800, 600], [600, 800],
                                 confidence=torch.tensor([0.5, 2.0]))
    f = 0.5 * 800 / math.tan(math.radians(DEFAULT_FOV_DEG) / 2)
    assert np.allclose(cams.focal, f)
    assert default_focal(800, 600) == pytest.approx(f)
    assert np.allclose(cams.confidence, [0.5, 1.0])  # clipped to [0, 1]
    cams2 = Cameras.object_facing(["a", "b"], R, [8, 8], [8, 8], focal=100.0)
    assert np.allclose(cams2.focal, 100.0)


def test_object_facing_errors():
    with pytest.raises(RelposeError):
        Cameras.object_facing(["a"], _rots(2), [1], [1])
    with pytest.raises(RelposeError):
        Cameras.object_facing(["a", "a"], _rots(2), [1, 1], [1, 1])
    with pytest.raises(RelposeError):
        Cameras.object_facing(["a"], _rots(1), [1], [1], distance=0)


def test_intrinsics_principal_point_at_centre():
    cams = Cameras.object_facing(["a"], _rots(1), [641], [480], focal=500.0)
    K = cams.intrinsics()[0]
    assert np.allclose(K, [[500, 0, 320.5], [0, 500, 240], [0, 0, 1]])


def test_opengl_c2w_matches_definition_and_roundtrips():
    R, t = _rots(4), np.random.default_rng(0).normal(size=(4, 3))
    c2w = opencv_to_opengl_c2w(R, t)
    for i in range(4):
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R[i], t[i]
        assert np.allclose(c2w[i], np.linalg.inv(w2c) @ np.diag([1, -1, -1, 1]))
        # OpenGL looks down -Z: -c2w[:3, 2] is the OpenCV optical axis R[2]
        assert np.allclose(-c2w[i, :3, 2], R[i, 2])
    R2, t2 = opengl_c2w_to_opencv(c2w)
    assert np.allclose(R2, R) and np.allclose(t2, t)


def test_pytorch3d_conversion():
    # A PyTorch3D camera maps X (row vector) to X @ R + T with +X left, +Y up.
    R_p, T_p = _rots(3, seed=3), np.random.default_rng(1).normal(size=(3, 3))
    R_cv, t_cv = opencv_from_pytorch3d(R_p, T_p)
    X = np.random.default_rng(2).normal(size=(3,))
    for i in range(3):
        x_p3d = X @ R_p[i] + T_p[i]
        x_cv = R_cv[i] @ X + t_cv[i]
        assert np.allclose(x_cv, [-x_p3d[0], -x_p3d[1], x_p3d[2]])
    R_back, T_back = pytorch3d_from_opencv(R_cv, t_cv)
    assert np.allclose(R_back, R_p) and np.allclose(T_back, T_p)
    assert np.allclose(np.linalg.det(R_cv), 1.0)
