"""Batch-agnostic rotation maths on torch tensors of shape (..., 3, 3).

Quaternions are scalar-first (w, x, y, z) everywhere in this package. Angles are radians.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor


def geodesic_distance(R1: Tensor, R2: Tensor) -> Tensor:
    """Angle (radians) of R1ᵀR2 for (..., 3, 3) inputs -> (...)."""
    rel = R1.transpose(-1, -2) @ R2
    return rotation_angle(rel)


def rotation_angle(R: Tensor) -> Tensor:
    """Rotation angle in [0, π] of (..., 3, 3) matrices, stable near 0 and π."""
    cos = (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    axis = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    sin = axis.norm(dim=-1) / 2.0
    return torch.atan2(sin, cos.clamp(-1.0, 1.0))


def random_rotations(
    n: int, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """n Haar-uniform rotations (n, 3, 3): normalised Gaussian quaternions."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    return quaternion_to_matrix(q).to(dtype)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternions (..., 4), scalar first, -> rotation matrices (..., 3, 3)."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        -1,
    )  # fmt: skip
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4), scalar first, w ≥ 0.

    Uses the largest of the four candidate denominators for numerical stability.
    """
    m = R
    t = torch.stack(
        [
            1 + m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ],
        -1,
    ).clamp_min(0.0)
    r = torch.sqrt(t)  # 2|w|, 2|x|, 2|y|, 2|z|
    cands = torch.stack(
        [
            torch.stack([t[..., 0], m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                         m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack([m[..., 2, 1] - m[..., 1, 2], t[..., 1], m[..., 1, 0] + m[..., 0, 1],
                         m[..., 0, 2] + m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1], t[..., 2],
                         m[..., 2, 1] + m[..., 1, 2]], -1),
            torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 2, 0] + m[..., 0, 2],
                         m[..., 2, 1] + m[..., 1, 2], t[..., 3]], -1),
        ],
        -2,
    ) / (2.0 * r.clamp_min(1e-12))[..., None]  # fmt: skip
    best = t.argmax(-1)
    pick = best[..., None, None].expand(best.shape + (1, 4))
    q = torch.take_along_dim(cands, pick, -2)[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def axis_angle_to_matrix(v: Tensor) -> Tensor:
    """Rotation vectors (..., 3) (axis × angle) -> (..., 3, 3), by Rodrigues' formula."""
    angle = v.norm(dim=-1, keepdim=True)
    half = angle / 2
    small = angle < 1e-8
    k = torch.where(small, 0.5 - angle**2 / 48, torch.sin(half) / angle.clamp_min(1e-12))
    q = torch.cat([torch.cos(half), v * k], -1)
    return quaternion_to_matrix(q)


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """(..., 3, 3) -> rotation vectors (..., 3) with angle in [0, π]."""
    q = matrix_to_quaternion(R)
    sin_half = q[..., 1:].norm(dim=-1, keepdim=True)
    angle = 2 * torch.atan2(sin_half, q[..., :1])
    scale = torch.where(sin_half < 1e-8, 2.0 + angle**2 / 12, angle / sin_half.clamp_min(1e-12))
    return q[..., 1:] * scale


def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """Zhou et al.'s 6-D representation (..., 6) (first two rows) -> (..., 3, 3) by Gram–Schmidt."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], -2)


def matrix_to_rotation_6d(R: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 6): the first two rows, flattened."""
    return R[..., :2, :].reshape(R.shape[:-2] + (6,))


def euler_yaw_pitch_roll(R: Tensor) -> Tensor:
    """(..., 3, 3) -> (..., 3) intrinsic Y-X-Z angles (yaw about +Y, pitch about +X, roll about +Z).

    In the OpenCV camera frame (+Y down, +Z forward) yaw turns the view left/right, pitch up/down
    and roll spins the image; R = Ry(yaw) @ Rx(pitch) @ Rz(roll).
    """
    pitch = torch.asin((-R[..., 1, 2]).clamp(-1.0, 1.0))
    yaw = torch.atan2(R[..., 0, 2], R[..., 2, 2])
    roll = torch.atan2(R[..., 1, 0], R[..., 1, 1])
    return torch.stack([yaw, pitch, roll], -1)


def look_at(centres: Tensor, target: Tensor | None = None, up: Tensor | None = None) -> Tensor:
    """R_cam_from_world (..., 3, 3) for OpenCV cameras at `centres` (..., 3) looking at `target`.

    Image +Y (down) points along -`up` projected onto the image plane; default up is world +Z.
    """
    if target is None:
        target = torch.zeros_like(centres)
    if up is None:
        up = torch.tensor([0.0, 0.0, 1.0], dtype=centres.dtype).expand_as(centres)
    z = torch.nn.functional.normalize(target - centres, dim=-1)
    x = torch.cross(z, up, dim=-1)
    degenerate = x.norm(dim=-1, keepdim=True) < 1e-6
    alt = torch.tensor([0.0, 1.0, 0.0], dtype=centres.dtype).expand_as(centres)
    x = torch.where(degenerate, torch.cross(z, alt, dim=-1), x)
    x = torch.nn.functional.normalize(x, dim=-1)
    y = torch.cross(z, x, dim=-1)
    return torch.stack([x, y, z], -2)


def rotate_about_z(R: Tensor, angle: Tensor | float) -> Tensor:
    """Apply an in-plane roll of `angle` radians (camera +Z axis) to R_cam_from_world."""
    a = torch.as_tensor(angle, dtype=R.dtype)
    c, s = torch.cos(a), torch.sin(a)
    zero, one = torch.zeros_like(c), torch.ones_like(c)
    Rz = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).reshape(a.shape + (3, 3))
    return Rz @ R


DEG = math.pi / 180.0
