"""Rotation maths against scipy's Rotation."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from relpose_cli.geometry import rotations as rot


@pytest.fixture
def R() -> torch.Tensor:
    return rot.random_rotations(500, torch.Generator().manual_seed(0), torch.float64)


def test_random_rotations_are_rotations(R):
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    assert torch.allclose(R @ R.transpose(-1, -2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(R), dtype=R.dtype))


def test_quaternion_matches_scipy(R):
    q = rot.matrix_to_quaternion(R).numpy()
    ref = Rotation.from_matrix(R.numpy()).as_quat(scalar_first=True)
    ref[ref[:, 0] < 0] *= -1
    np.testing.assert_allclose(q, ref, atol=1e-12)
    back = rot.quaternion_to_matrix(torch.from_numpy(ref))
    np.testing.assert_allclose(back.numpy(), R.numpy(), atol=1e-12)


def test_axis_angle_matches_scipy(R):
    v = rot.matrix_to_axis_angle(R).numpy()
    np.testing.assert_allclose(v, Rotation.from_matrix(R.numpy()).as_rotvec(), atol=1e-10)
    np.testing.assert_allclose(
        rot.axis_angle_to_matrix(torch.from_numpy(v)).numpy(), R.numpy(), atol=1e-10
    )


def test_near_identity_and_half_turn():
    small = torch.tensor([[1e-10, 0.0, 0.0], [0.0, math.pi, 0.0]], dtype=torch.float64)
    M = rot.axis_angle_to_matrix(small)
    np.testing.assert_allclose(
        M.numpy(), Rotation.from_rotvec(small.numpy()).as_matrix(), atol=1e-12
    )
    assert torch.allclose(rot.rotation_angle(M), torch.tensor([1e-10, math.pi], dtype=M.dtype))


def test_6d_roundtrip_and_batch_shapes(R):
    Rb = R[:12].reshape(3, 4, 3, 3)
    assert rot.matrix_to_rotation_6d(Rb).shape == (3, 4, 6)
    assert torch.allclose(rot.rotation_6d_to_matrix(rot.matrix_to_rotation_6d(Rb)), Rb, atol=1e-12)
    assert rot.matrix_to_quaternion(Rb).shape == (3, 4, 4)


def test_geodesic_distance_matches_scipy(R):
    d = rot.geodesic_distance(R[:-1], R[1:]).numpy()
    ref = (
        Rotation.from_matrix(R[:-1].numpy()).inv() * Rotation.from_matrix(R[1:].numpy())
    ).magnitude()
    np.testing.assert_allclose(d, ref, atol=1e-10)


def test_yaw_pitch_roll_matches_scipy_intrinsic_YXZ(R):
    ypr = rot.euler_yaw_pitch_roll(R).numpy()
    np.testing.assert_allclose(Rotation.from_euler("YXZ", ypr).as_matrix(), R.numpy(), atol=1e-10)


def test_look_at_points_camera_at_target_with_world_up_up():
    centres = torch.tensor([[0.0, -2.0, 0.0], [2.0, 0.0, 1.0]], dtype=torch.float64)
    R = rot.look_at(centres)
    forward = R[:, 2]
    assert torch.allclose(forward, -centres / centres.norm(dim=-1, keepdim=True))
    up_in_cam = R @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    assert (up_in_cam[:, 1] < 0).all()  # world up points to image -Y (up on screen)
    assert torch.allclose(torch.linalg.det(R), torch.ones(2, dtype=R.dtype))


def test_numpy_conversions_match_scipy(R):
    """The torch-free, scipy-free conversions of the geometry-only steps (COLMAP quaternions,
    the solve table's yaw / pitch / roll)."""
    from relpose_cli.geometry import rotations_np

    M = R.numpy()
    special = np.stack([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                        np.diag([-1.0, -1, 1])])
    for mats in (M, special):
        q = rotations_np.matrix_to_quaternion(mats)
        ref = Rotation.from_matrix(mats).as_quat(scalar_first=True)
        ref[ref[:, 0] < 0] *= -1
        same = np.minimum(np.abs(q - ref).max(1), np.abs(q + ref).max(1))  # w = 0: either sign
        assert same.max() < 1e-12
        np.testing.assert_allclose(rotations_np.quaternion_to_matrix(q), mats, atol=1e-12)
    np.testing.assert_allclose(rotations_np.yaw_pitch_roll(M),
                               Rotation.from_matrix(M).as_euler("YXZ", degrees=True), atol=1e-9)
