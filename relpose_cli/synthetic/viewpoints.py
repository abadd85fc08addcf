"""Cameras of rendered sequences: look-at rotations on a turntable band or the whole sphere,
roll, and the full-frame pinhole camera of a view (OpenCV R_cam_from_world, object at the origin).
"""

from __future__ import annotations

import math

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.synthetic.render import Camera


def look_at_np(centre: np.ndarray, up: np.ndarray) -> np.ndarray:
    """R_cam_from_world (3, 3) of an OpenCV camera at `centre` looking at the origin.

    Image -Y (up on screen) is `up` projected onto the image plane.
    """
    z = -centre / np.linalg.norm(centre)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
        if np.linalg.norm(x) < 1e-8:
            x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], 0)


def _roll(R: np.ndarray, angle: float) -> np.ndarray:
    """Rotate the camera about its optical axis by `angle` (radians): Rz(angle) @ R."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def sample_rotations(rng: np.random.Generator, n: int, mode: str = "band") -> np.ndarray:
    """n camera rotations (n, 3, 3) looking at the origin.

    band: up = object +Z tilted by ≤ 10° per sequence, azimuth U(0, 360°), elevation U(-10°, 50°),
    roll U(±15°) (8 % of views U(±60°), 2 % any). sphere: Haar-uniform rotations.
    """
    if mode == "sphere":
        return np.stack([_random_rotation(rng) for _ in range(n)])
    if mode != "band":
        raise RelposeError(f"unknown camera mode {mode!r} (use band or sphere)")
    tilt_axis = np.array([*rng.normal(size=2), 0.0])
    up = _axis_angle(tilt_axis, math.radians(rng.uniform(0, 10))) @ np.array([0, 0, 1.0])
    # orthonormal frame around `up`
    a = np.cross(up, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    out = []
    for _ in range(n):
        az = rng.uniform(0, 2 * math.pi)
        el = math.radians(rng.uniform(-10, 50))
        d = math.cos(el) * (math.cos(az) * a + math.sin(az) * b) + math.sin(el) * up
        R = look_at_np(d, up)
        u = rng.random()
        roll = rng.uniform(-15, 15) if u < 0.9 else rng.uniform(-60, 60) if u < 0.98 \
            else rng.uniform(-180, 180)
        out.append(_roll(R, math.radians(roll)))
    return np.stack(out)


def frame_camera(
    R: np.ndarray, distance: float, frame: int, fill: float, offset: tuple[float, float] = (0, 0)
) -> Camera:
    """Full-frame camera with t = (0, 0, d): the unit sphere projects to radius fill·frame/2.

    `offset` shifts the principal point (in units of the frame size) so the object is off-centre.
    """
    alpha = math.asin(min(1.0 / distance, 0.999))
    f = fill * frame / 2 / math.tan(alpha)
    return Camera(R, np.array([0.0, 0.0, distance]), f, f, frame / 2 + offset[0] * frame,
                  frame / 2 + offset[1] * frame, frame, frame)
