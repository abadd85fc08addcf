"""Rotation sets on SO(3): the HEALPix equivolumetric grid, super-Fibonacci spirals, random samples.

The HEALPix grid follows Implicit-PDF: each HEALPix pixel centre on S² (the camera's optical axis
direction) is combined with 6·2^L evenly spaced tilts about that axis, giving 72·8^L rotations of
(approximately) equal volume: 576 at L=1, 4,608 at L=2, 36,864 at L=3, 294,912 at L=4.
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.rotations import quaternion_to_matrix, random_rotations
from relpose_cli.io import atomic_path


def healpix_grid_size(level: int) -> int:
    """Number of rotations in the level-`level` grid: 72·8^level."""
    return 72 * 8**level


def _cache_dir() -> Path:
    return Path(os.environ.get("RELPOSE_CACHE", Path.home() / ".cache" / "relpose"))


def _compute_healpix_grid(level: int) -> np.ndarray:
    import healpy  # imported here: it pulls matplotlib, which `relpose --help` should not pay for

    nside = 2**level
    npix = healpy.nside2npix(nside)
    theta, phi = healpy.pix2ang(nside, np.arange(npix))
    tilts = np.linspace(0.0, 2.0 * np.pi, 6 * 2**level, endpoint=False)
    # ZYZ Euler (phi, theta, tilt): the third column (the rotated z axis) is the HEALPix direction.
    angles = np.stack(
        [
            np.repeat(phi, len(tilts)),
            np.repeat(theta, len(tilts)),
            np.tile(tilts, npix),
        ],
        -1,
    )
    return Rotation.from_euler("ZYZ", angles).as_matrix()


@functools.lru_cache(maxsize=4)
def _healpix_grid_np(level: int) -> np.ndarray:
    """The grid from healpy, kept as .npy in the user cache: importing healpy costs ~1 s a run."""
    path = _cache_dir() / f"so3_healpix_level{level}.npy"
    size = healpix_grid_size(level)
    try:
        grid = np.load(path)
        if grid.shape == (size, 3, 3):
            return grid
    except (OSError, ValueError):
        pass
    grid = _compute_healpix_grid(level)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, grid)
    except (OSError, RelposeError):
        pass  # a read-only home only costs the recomputation
    return grid


def healpix_grid(level: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """The equivolumetric HEALPix grid of SO(3) at `level`, (72·8^level, 3, 3)."""
    if level < 0 or level > 5:
        raise ValueError(f"HEALPix level must be in 0..5, got {level}")
    return torch.from_numpy(_healpix_grid_np(level)).to(dtype)


def _psi() -> float:
    """Real root of ψ⁴ = ψ + 4 (Alexa, Super-Fibonacci Spirals, CVPR 2022)."""
    roots = np.roots([1.0, 0.0, 0.0, -1.0, -4.0])
    return float(max(r.real for r in roots if abs(r.imag) < 1e-12))


def super_fibonacci(n: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """n near-uniform rotations (n, 3, 3) from a super-Fibonacci spiral of unit quaternions."""
    s = torch.arange(n, dtype=torch.float64) + 0.5
    r = torch.sqrt(s / n)
    big_r = torch.sqrt(1.0 - s / n)
    alpha = 2.0 * math.pi * s / math.sqrt(2.0)
    beta = 2.0 * math.pi * s / _psi()
    q = torch.stack(
        [
            r * torch.sin(alpha),
            r * torch.cos(alpha),
            big_r * torch.sin(beta),
            big_r * torch.cos(beta),
        ],
        -1,
    )
    return quaternion_to_matrix(q).to(dtype)


def uniform_samples(
    n: int, generator: torch.Generator | None = None, dtype: torch.dtype = torch.float32
) -> Tensor:
    """n Haar-uniform random rotations (n, 3, 3)."""
    return random_rotations(n, generator=generator, dtype=dtype)
