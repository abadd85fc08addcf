"""Rotation conversions in numpy, for the steps that import neither torch nor scipy.

A solve that the geometry places alone writes COLMAP quaternions and prints yaw / pitch / roll;
importing `scipy.spatial.transform` for that costs about 0.4 s (the package imports its k-d
trees and hulls first), an eighth of a five-photo solve. The formulas are those of
`geometry.rotations` (torch); tests/test_rotations.py checks both against scipy.
"""

from __future__ import annotations

import numpy as np


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions, scalar first, w >= 0, from
    the largest of the four candidate denominators (stable for every rotation)."""
    m = np.asarray(R, np.float64)
    d0, d1, d2 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    t = np.stack([1 + d0 + d1 + d2, 1 + d0 - d1 - d2, 1 - d0 + d1 - d2, 1 - d0 - d1 + d2], -1)
    t = np.maximum(t, 0.0)
    a, b = m[..., 2, 1] - m[..., 1, 2], m[..., 2, 1] + m[..., 1, 2]
    c, d = m[..., 0, 2] - m[..., 2, 0], m[..., 0, 2] + m[..., 2, 0]
    e, f = m[..., 1, 0] - m[..., 0, 1], m[..., 1, 0] + m[..., 0, 1]
    cands = np.stack([np.stack([t[..., 0], a, c, e], -1), np.stack([a, t[..., 1], f, d], -1),
                      np.stack([c, f, t[..., 2], b], -1), np.stack([e, d, b, t[..., 3]], -1)],
                     -2)
    best = t.argmax(-1)[..., None, None]
    q = np.take_along_axis(cands, np.broadcast_to(best, best.shape[:-1] + (4,)), -2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions, scalar first (normalised here) -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    m = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                  2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                  2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    return m.reshape(q.shape[:-1] + (3, 3))


def yaw_pitch_roll(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) intrinsic Y-X-Z angles in degrees, R = Ry(yaw) Rx(pitch) Rz(roll)
    (`geometry.rotations.euler_yaw_pitch_roll`)."""
    m = np.asarray(R, np.float64)
    pitch = np.arcsin(np.clip(-m[..., 1, 2], -1.0, 1.0))
    yaw = np.arctan2(m[..., 0, 2], m[..., 2, 2])
    roll = np.arctan2(m[..., 1, 0], m[..., 1, 1])
    return np.degrees(np.stack([yaw, pitch, roll], -1))


def relative_errors_deg(R: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    """Angles (degrees) between the estimated and true relative rotations R_j R_iᵀ of every
    ordered pair i != j of (N, 3, 3) R_cam_from_world sets (the evaluation's pairwise error)."""
    R, R_gt = np.asarray(R, np.float64), np.asarray(R_gt, np.float64)
    n = len(R)
    i, j = (a.ravel() for a in np.meshgrid(range(n), range(n), indexing="ij"))
    i, j = i[i != j], j[i != j]
    T = np.swapaxes
    M = T(R[j] @ T(R[i], 1, 2), 1, 2) @ (R_gt[j] @ T(R_gt[i], 1, 2))
    cos = np.clip((np.trace(M, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))
