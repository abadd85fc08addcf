"""Cameras (numpy, float64) in the package convention, plus conversions to other conventions.

Internal convention: OpenCV / COLMAP world-to-camera, `x_cam = R @ x_world + t`, camera axes
+X right, +Y down, +Z forward. Pinhole intrinsics with one focal length (pixels) and the principal
point at the image centre (W/2, H/2) in COLMAP pixel coordinates.

Default intrinsics: RelPose does not estimate focal length. Without `--focal` we assume a field of
view of DEFAULT_FOV_DEG = 60° across the *longer* image side (focal = 0.5·max(W, H)/tan(30°)
≈ 0.87·max(W, H)): between a phone's main camera (~65-70°) and the narrower views of CO3D-style
object videos. It only affects exported frusta and intrinsics, never the rotations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from relpose_cli.errors import RelposeError

DEFAULT_FOV_DEG = 60.0
FLIP_XY = np.diag([-1.0, -1.0, 1.0])  # F: PyTorch3D camera axes <-> OpenCV camera axes
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


def default_focal(width: float, height: float, fov_deg: float = DEFAULT_FOV_DEG) -> float:
    """Focal length (pixels) giving `fov_deg` across the longer image side."""
    return 0.5 * max(width, height) / math.tan(math.radians(fov_deg) / 2)


@dataclass
class Cameras:
    """N cameras. R (N, 3, 3) R_cam_from_world, t (N, 3), focal (N,) px, width/height (N,) int,
    confidence (N,) in [0, 1], meta: model id / solver settings (written to cams.json)."""

    names: list[str]
    R: np.ndarray
    t: np.ndarray
    focal: np.ndarray
    width: np.ndarray
    height: np.ndarray
    confidence: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.names)
        self.names = [str(s) for s in self.names]
        self.R = np.asarray(self.R, dtype=np.float64).reshape(n, 3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(n, 3)
        self.focal = np.asarray(self.focal, dtype=np.float64).reshape(n)
        self.width = np.asarray(self.width).astype(np.int64).reshape(n)
        self.height = np.asarray(self.height).astype(np.int64).reshape(n)
        self.confidence = np.asarray(self.confidence, dtype=np.float64).reshape(n)
        if len(set(self.names)) != n:
            raise RelposeError("camera names must be unique")
        if np.any(self.focal <= 0) or np.any(self.width <= 0) or np.any(self.height <= 0):
            raise RelposeError("focal lengths and image sizes must be positive")

    def __len__(self) -> int:
        return len(self.names)

    # -- derived quantities ------------------------------------------------------------------

    def centres(self) -> np.ndarray:
        """Camera centres in world coordinates (N, 3): C = -Rᵀ t."""
        return -np.einsum("nji,nj->ni", self.R, self.t)

    def principal_points(self) -> np.ndarray:
        """(N, 2) principal points (W/2, H/2), COLMAP pixel convention."""
        return np.stack([self.width / 2.0, self.height / 2.0], axis=1)

    def intrinsics(self) -> np.ndarray:
        """(N, 3, 3) pinhole K matrices."""
        K = np.zeros((len(self), 3, 3))
        K[:, 0, 0] = K[:, 1, 1] = self.focal
        K[:, :2, 2] = self.principal_points()
        K[:, 2, 2] = 1.0
        return K

    def world_to_cam(self) -> np.ndarray:
        """(N, 4, 4) [R | t] world-to-camera matrices (OpenCV axes)."""
        M = np.tile(np.eye(4), (len(self), 1, 1))
        M[:, :3, :3] = self.R
        M[:, :3, 3] = self.t
        return M

    def to_opengl_c2w(self) -> np.ndarray:
        """(N, 4, 4) camera-to-world with OpenGL camera axes (+X right, +Y up, -Z forward),
        as nerfstudio / instant-ngp want: c2w = inv([R | t]) @ diag(1, -1, -1, 1)."""
        return opencv_to_opengl_c2w(self.R, self.t)

    def viewing_directions(self) -> np.ndarray:
        """(N, 3) unit optical axes (camera +Z) in world coordinates: the rows R[2]."""
        return self.R[:, 2, :].copy()

    # -- constructors --------------------------------------------------------------------------

    @classmethod
    def object_facing(
        cls,
        names: Sequence[str],
        R: Any,
        widths: Sequence[int] | np.ndarray,
        heights: Sequence[int] | np.ndarray,
        distance: float = 1.0,
        focal: float | Sequence[float] | None = None,
        confidence: Sequence[float] | np.ndarray | None = None,
        meta: dict[str, Any] | None = None,
    ) -> Cameras:
        """Cameras that all look at the world origin (the object centre): t = (0, 0, distance).

        R: (N, 3, 3) R_cam_from_world (numpy or torch). focal None -> DEFAULT_FOV_DEG on the
        longer side of each image; a number -> the same focal for all; a sequence -> per image.
        """
        if not (distance > 0 and math.isfinite(distance)):
            raise RelposeError(f"distance must be a positive number, got {distance}")
        if hasattr(R, "detach"):
            R = R.detach().cpu().double().numpy()
        R = np.asarray(R, dtype=np.float64)
        n = len(names)
        if R.shape != (n, 3, 3):
            raise RelposeError(f"expected {n} rotations (N, 3, 3), got shape {R.shape}")
        w = np.asarray(widths, dtype=np.int64).reshape(n)
        h = np.asarray(heights, dtype=np.int64).reshape(n)
        if focal is None:
            f = np.array([default_focal(a, b) for a, b in zip(w, h, strict=True)])
        else:
            f = np.broadcast_to(np.asarray(focal, dtype=np.float64), (n,)).copy()
        t = np.tile(np.array([0.0, 0.0, float(distance)]), (n, 1))
        if hasattr(confidence, "detach"):
            confidence = confidence.detach().cpu().double().numpy()  # type: ignore[union-attr]
        conf = np.ones(n) if confidence is None else np.asarray(confidence, dtype=np.float64)
        return cls(list(names), R, t, f, w, h, np.clip(conf, 0.0, 1.0), dict(meta or {}))


# ---------------------------------------------------------------------------------------------
# Conventions at the boundaries


def opencv_from_pytorch3d(R_p3d: np.ndarray, T_p3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PyTorch3D / CO3D (R (..., 3, 3) row-vector, T (..., 3)) -> OpenCV (R_cv, t_cv).

    PyTorch3D: x_cam = X @ R + T with camera axes +X left, +Y up. Hence R_cv = F @ Rᵀ,
    t_cv = F @ T with F = diag(-1, -1, 1).
    """
    R_p3d = np.asarray(R_p3d, dtype=np.float64)
    T_p3d = np.asarray(T_p3d, dtype=np.float64)
    return FLIP_XY @ np.swapaxes(R_p3d, -1, -2), T_p3d @ FLIP_XY


def pytorch3d_from_opencv(R_cv: np.ndarray, t_cv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of `opencv_from_pytorch3d`: R = R_cvᵀ @ F, T = F @ t_cv."""
    R_cv = np.asarray(R_cv, dtype=np.float64)
    t_cv = np.asarray(t_cv, dtype=np.float64)
    return np.swapaxes(R_cv, -1, -2) @ FLIP_XY, t_cv @ FLIP_XY


def opencv_to_opengl_c2w(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """OpenCV world-to-camera (R (N, 3, 3), t (N, 3)) -> OpenGL camera-to-world (N, 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    c2w = np.tile(np.eye(4), (R.shape[0], 1, 1))
    c2w[:, :3, :3] = np.swapaxes(R, -1, -2)
    c2w[:, :3, 3] = -np.einsum("nji,nj->ni", R, t)
    return c2w @ OPENGL_FROM_OPENCV


def opengl_c2w_to_opencv(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """OpenGL camera-to-world (N, 4, 4) -> OpenCV world-to-camera (R (N, 3, 3), t (N, 3))."""
    c2w_cv = np.asarray(c2w, dtype=np.float64) @ OPENGL_FROM_OPENCV
    R = np.swapaxes(c2w_cv[:, :3, :3], -1, -2)
    t = -np.einsum("nij,nj->ni", R, c2w_cv[:, :3, 3])
    return R, t


FOCAL_SOURCES = {"option": "--focal", "exif": "EXIF", "colmap": "COLMAP self-calibration",
                 "default": f"default {DEFAULT_FOV_DEG:g}° field of view"}


def describe_focal(focal: np.ndarray, source: str | None) -> str:
    """'277.1 px (EXIF)', or a range where the photos' focals differ: what the solve reports."""
    f = sorted(set(np.round(np.asarray(focal, np.float64), 1).tolist()))  # np.unique imports ma
    shown = f"{f[0]:.1f} px" if len(f) == 1 else f"{f[0]:.1f}–{f[-1]:.1f} px"
    return f"{shown} ({FOCAL_SOURCES.get(source or '', 'source not recorded')})"
