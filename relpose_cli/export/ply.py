"""Camera frusta as a coloured ASCII PLY mesh (opens in MeshLab, Blender, trimesh).

Per camera: a pyramid with its apex at the camera centre and its base the image rectangle at depth
`scale` (aspect ratio and field of view from width, height, focal), plus an "up" triangle above
the top edge of the image (towards image -Y), so roll is visible. 8 vertices and 7 triangles per
camera; per-vertex `red green blue` uchar colours from a qualitative colormap. An optional grey
octahedron marks the object centre (the world origin).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relpose_cli.geometry.cameras import Cameras
from relpose_cli.io import atomic_path

VERTS_PER_CAMERA = 8
FACES_PER_CAMERA = 7
CENTRE_COLOUR = (160, 160, 160)


def camera_colours(n: int) -> np.ndarray:
    """(n, 3) uint8 distinct colours: matplotlib's tab10 (tab20 beyond 10 cameras), cycled."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    k = cmap.N
    rgb = np.array([cmap(i % k)[:3] for i in range(n)])
    return np.round(rgb * 255).astype(np.uint8)


def default_scale(cams: Cameras) -> float:
    """Frustum depth: 0.25 x the median camera distance from the origin (0.25 if all at 0)."""
    d = np.linalg.norm(cams.centres(), axis=1)
    med = float(np.median(d)) if len(d) else 0.0
    return 0.25 * med if med > 1e-9 else 0.25


def frustum_points_cam(width: float, height: float, focal: float, scale: float) -> np.ndarray:
    """(8, 3) frustum vertices in camera coordinates (OpenCV axes): apex, 4 image corners
    (top-left, top-right, bottom-right, bottom-left) at depth `scale`, up-triangle (3)."""
    hx = 0.5 * width / focal * scale
    hy = 0.5 * height / focal * scale
    z = scale
    up_h = 0.6 * min(hx, hy)
    return np.array([
        [0.0, 0.0, 0.0],
        [-hx, -hy, z], [hx, -hy, z], [hx, hy, z], [-hx, hy, z],
        [-0.5 * hx, -hy - 0.15 * up_h, z], [0.5 * hx, -hy - 0.15 * up_h, z],
        [0.0, -hy - 1.15 * up_h, z],
    ])


# Triangles over the 8 vertices above: 4 sides, the image rectangle (2), the up marker.
_FACES = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1], [1, 3, 2], [1, 4, 3], [5, 6, 7]])


def frusta_mesh(
    cams: Cameras, scale: float | None = None, centre_marker: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World-space mesh of all frusta: vertices (V, 3), faces (F, 3) int, colours (V, 3) uint8."""
    s = default_scale(cams) if scale is None else float(scale)
    colours = camera_colours(len(cams))
    C = cams.centres()
    verts, faces, cols = [], [], []
    for i in range(len(cams)):
        pc = frustum_points_cam(cams.width[i], cams.height[i], cams.focal[i], s)
        pw = pc @ cams.R[i] + C[i]  # X = Rᵀ x_cam + C, row-vector form
        faces.append(_FACES + len(verts) * VERTS_PER_CAMERA)
        verts.append(pw)
        cols.append(np.tile(colours[i], (VERTS_PER_CAMERA, 1)))
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    Cc = np.concatenate(cols)
    if centre_marker:
        r = 0.08 * s
        octa = np.array([[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]])
        of = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                       [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]) + len(V)
        V = np.concatenate([V, octa])
        F = np.concatenate([F, of])
        Cc = np.concatenate([Cc, np.tile(np.array(CENTRE_COLOUR, np.uint8), (6, 1))])
    return V, F.astype(np.int64), Cc.astype(np.uint8)


def write_ply(
    cams: Cameras, path: str | Path, scale: float | None = None, centre_marker: bool = True
) -> Path:
    """Write the frusta mesh as ASCII PLY (atomically); returns the path.

    scale: frustum depth in world units (None -> `default_scale`).
    """
    V, F, C = frusta_mesh(cams, scale, centre_marker)
    header = [
        "ply",
        "format ascii 1.0",
        "comment relpose camera frusta (OpenCV world frame; object centre at the origin)",
        f"element vertex {len(V)}",
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue",
        f"element face {len(F)}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    body = [f"{x:.7g} {y:.7g} {z:.7g} {r} {g} {b}"
            for (x, y, z), (r, g, b) in zip(V.tolist(), C.tolist(), strict=True)]
    body += [f"3 {a} {b} {c}" for a, b, c in F.tolist()]
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(header + body) + "\n", encoding="ascii")
    return path
