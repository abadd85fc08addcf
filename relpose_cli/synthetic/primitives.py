"""What procedural objects are built from: trimesh primitives, transforms and materials.

A `Piece` is one mesh with its material, before `procedural` normalises the object into the
unit sphere."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import trimesh
import trimesh.creation as tc

from relpose_cli.synthetic.render import (
    MODE_CYLINDRICAL,
    MODE_SOLID,
    MODE_TRIPLANAR,
)
from relpose_cli.synthetic.textures import ASYM_TEXTURES, random_color, tex_rings


@dataclass
class Piece:
    """A trimesh mesh plus its material before normalisation."""

    mesh: trimesh.Trimesh
    mode: int = MODE_SOLID
    color: np.ndarray = field(default_factory=lambda: np.array([0.7, 0.7, 0.7]))
    texture: np.ndarray | None = None
    tex_scale: tuple[float, float] = (1.0, 1.0)
    color_fn: Callable[[np.ndarray], np.ndarray] | None = None
    specular: float = 0.15
    smooth: bool = True


def material(rng: np.random.Generator, symmetric: bool, mapping: int = MODE_TRIPLANAR) -> dict:
    """Random material: plain/rings when `symmetric`, else sometimes a decal texture."""
    spec = float(rng.choice([0.05, 0.15, 0.35, 0.6]))
    if symmetric:
        if mapping == MODE_CYLINDRICAL and rng.random() < 0.5:
            return dict(mode=MODE_CYLINDRICAL, color=np.ones(3), texture=tex_rings(rng),
                        specular=spec)
        return dict(color=random_color(rng), specular=spec)
    tex = ASYM_TEXTURES[int(rng.integers(len(ASYM_TEXTURES)))](rng)
    scale = (1.0, 1.0) if mapping != MODE_TRIPLANAR else (float(rng.choice([1, 1, 2])),) * 2
    return dict(mode=mapping, color=np.ones(3), texture=tex, tex_scale=scale, specular=spec)


def solid(rng: np.random.Generator, color: np.ndarray | None = None) -> dict:
    """A plain material: one colour, a random specularity."""
    return dict(color=random_color(rng) if color is None else color,
                specular=float(rng.choice([0.05, 0.2, 0.5])))


def at(x: float = 0, y: float = 0, z: float = 0) -> np.ndarray:
    return trimesh.transformations.translation_matrix([x, y, z])


def rx(a: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(a, [1, 0, 0])


def ry(a: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(a, [0, 1, 0])


def rz(a: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(a, [0, 0, 1])


def cuboid(x: float, y: float, z: float, T: np.ndarray | None = None) -> trimesh.Trimesh:
    return tc.box((x, y, z), transform=T)


def cyl(r: float, h: float, T: np.ndarray | None = None, sections: int = 40) -> trimesh.Trimesh:
    return tc.cylinder(radius=r, height=h, sections=sections, transform=T)


def lathe(profile: np.ndarray, sections: int = 48) -> trimesh.Trimesh:
    """Surface of revolution about Z of a (radius, z) polyline (K, 2)."""
    return tc.revolve(np.asarray(profile, np.float64), sections=sections)
