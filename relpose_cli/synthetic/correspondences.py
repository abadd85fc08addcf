"""Dense ground-truth correspondences between two rendered views, from depth.

A render gives, for free, what a photo pair never does: where every object pixel of view i lands
in view j, and whether it is seen there. For a grid of pixel centres of view i on the object, the
depth z_i and camera i give the surface point X; camera j projects it to (u_j, v_j, z_j), and the
point is visible in j when it lands inside the image on the object and view j's own depth there
agrees with z_j (a depth test: otherwise another part of the object hides it). This is the label
set for learning local descriptors with wide baselines (0–180°): hundreds of labels a pair
instead of one rotation.

Conventions: OpenCV cameras, x_cam = R @ X + t (`render.Camera`); pixel (0, 0) is the top-left
corner, so the centre of pixel (row r, column c) is (c + 0.5, r + 0.5); depth maps are camera z
with inf off the object (`Renderer.render(..., with_depth=True)`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from relpose_cli.synthetic.render import Camera

DEPTH_TOLERANCE = 0.01  # relative depth disagreement still counted as the same surface


@dataclass
class Correspondences:
    """Matches of a pixel grid of view i in view j.

    pixels_i (M, 2) and pixels_j (M, 2) float (u, v) pixel coordinates; points (M, 3) the surface
    points in world coordinates; visible (M,) bool: inside view j and not occluded there.
    """

    pixels_i: np.ndarray
    pixels_j: np.ndarray
    points: np.ndarray
    visible: np.ndarray


def sample_depth(depth: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Depth (M,) at pixel coordinates (M, 2): bilinear between the four nearest pixel centres
    where all four are on the object, else the depth of the pixel the point falls in."""
    h, w = depth.shape
    cols = np.clip(np.floor(pixels[:, 0]).astype(int), 0, w - 1)
    rows = np.clip(np.floor(pixels[:, 1]).astype(int), 0, h - 1)
    z = depth[rows, cols].astype(np.float64)
    u, v = pixels[:, 0] - 0.5, pixels[:, 1] - 0.5  # in units where pixel centres are integers
    c0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    r0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    a, b = np.clip(u - c0, 0, 1), np.clip(v - r0, 0, 1)
    corners = np.stack([depth[r0, c0], depth[r0, c0 + 1], depth[r0 + 1, c0],
                        depth[r0 + 1, c0 + 1]]).astype(np.float64)
    ok = np.isfinite(corners).all(0)
    with np.errstate(invalid="ignore"):
        bilinear = ((1 - b) * ((1 - a) * corners[0] + a * corners[1])
                    + b * ((1 - a) * corners[2] + a * corners[3]))
    return np.where(ok, bilinear, z)


def backproject(depth: np.ndarray, cam: Camera, pixels: np.ndarray) -> np.ndarray:
    """World points (M, 3) of pixel coordinates (M, 2), their depth sampled from `depth`."""
    z = sample_depth(depth, pixels)
    rays = np.stack([(pixels[:, 0] - cam.cx) / cam.fx, (pixels[:, 1] - cam.cy) / cam.fy,
                     np.ones(len(pixels))], 1)
    x_cam = rays * z[:, None]
    X = np.full_like(x_cam, np.nan)  # nan off the object
    on = np.isfinite(z)
    X[on] = (x_cam[on] - np.asarray(cam.t, np.float64)) @ np.asarray(cam.R, np.float64)
    return X


def grid_pixels(depth: np.ndarray, stride: int) -> np.ndarray:
    """Centres (M, 2) of every `stride`-th pixel (offset stride // 2) that lies on the object."""
    rows, cols = np.mgrid[stride // 2:depth.shape[0]:stride, stride // 2:depth.shape[1]:stride]
    on = np.isfinite(depth[rows, cols])
    return np.stack([cols[on] + 0.5, rows[on] + 0.5], 1).astype(np.float64)


def correspondences(depth_i: np.ndarray, cam_i: Camera, depth_j: np.ndarray, cam_j: Camera,
                    stride: int = 8, tolerance: float = DEPTH_TOLERANCE) -> Correspondences:
    """Ground-truth matches in view j of view i's object pixels on a `stride` grid.

    depth_i, depth_j: (H, W) camera z (inf off the object) of the two views.
    """
    pix_i = grid_pixels(depth_i, stride)
    X = backproject(depth_i, cam_i, pix_i)
    x_cam = X @ np.asarray(cam_j.R, np.float64).T + np.asarray(cam_j.t, np.float64)
    z = x_cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pix_j = np.stack([cam_j.fx * x_cam[:, 0] / z + cam_j.cx,
                          cam_j.fy * x_cam[:, 1] / z + cam_j.cy], 1)
    h, w = depth_j.shape
    inside = (z > 0) & (pix_j[:, 0] >= 0) & (pix_j[:, 0] < w) & (pix_j[:, 1] >= 0) \
        & (pix_j[:, 1] < h)
    seen = np.full(len(z), np.inf)
    seen[inside] = sample_depth(depth_j, pix_j[inside])
    visible = inside & (np.abs(seen - z) <= tolerance * np.abs(z))
    return Correspondences(pix_i, pix_j, X, visible)
