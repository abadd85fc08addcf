"""What to render: the description of one object (a procedural instance or a mesh file).

A plain record, so that the builders (`procedural`, `meshes`) and the catalogue (`objects`) can all
name it without importing each other.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ObjectSpec:
    """What to render: a procedural object (category + seed) or a mesh file, plus split metadata.

    `symmetry` describes the object's rotational symmetry about its +Z (up) axis: "none", "2",
    "4" (N-fold), "inf" (continuous about Z) or "sphere" (every rotation). `source` is
    "procedural" or the mesh collection name; `path` is the mesh file for meshes.
    """

    name: str
    category: str
    symmetry: str = "none"
    source: str = "procedural"
    seed: int = 0
    path: str = ""
    up: str = "z"
