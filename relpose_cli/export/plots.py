"""A static PNG of the camera frusta around the object (matplotlib, Agg backend).

Same geometry and colours as the PLY export (`export.ply.frusta_mesh`). With thumbnails, a strip
of the photos under the 3-D view, each framed in its camera's colour.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.export.ply import VERTS_PER_CAMERA, camera_colours, default_scale, frusta_mesh
from relpose_cli.geometry.cameras import Cameras
from relpose_cli.io import atomic_path
from relpose_cli.log import logger

# Frustum edges over the 8 per-camera vertices (apex 0, corners 1-4, up marker 5-7).
_EDGES = [(0, 1), (0, 2), (0, 3), (0, 4), (1, 2), (2, 3), (3, 4), (4, 1), (5, 6), (6, 7), (7, 5)]


def load_thumbnails(cams: Cameras, images_root: str | Path, max_side: int = 160
                    ) -> dict[str, np.ndarray]:
    """Thumbnails (h, w, 3) uint8 of the images in `images_root` (missing ones are skipped)."""
    from relpose_cli.data.folder import thumbnail

    root = Path(images_root)
    if (root / "images").is_dir() and not (root / cams.names[0]).exists():
        root = root / "images"
    out = {}
    for name in cams.names:
        p = root / name
        if p.is_file():
            try:
                out[name] = thumbnail(p, max_side)
            except RelposeError as e:
                logger.warning("no thumbnail for %s: %s", name, e)
    return out


def write_plot(
    cams: Cameras,
    path: str | Path,
    scale: float | None = None,
    thumbnails: Mapping[str, np.ndarray] | None = None,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """Render the frusta to a PNG (atomically); returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    s = default_scale(cams) if scale is None else float(scale)
    V, _, _ = frusta_mesh(cams, s, centre_marker=False)
    # Plot axes (x, z, -y): the world's -Y (image up for camera 0) points up on the page.
    V = np.stack([V[:, 0], V[:, 2], -V[:, 1]], axis=1)
    colours = camera_colours(len(cams)) / 255.0
    thumbs = [n for n in cams.names if thumbnails and n in thumbnails]

    fig = Figure(figsize=(8, 8 if not thumbs else 9.6), dpi=dpi)
    top = 0.80 if thumbs else 1.0
    ax = fig.add_axes((0.0, 1.0 - top, 1.0, top * 0.95), projection="3d")
    for i, name in enumerate(cams.names):
        P = V[i * VERTS_PER_CAMERA:(i + 1) * VERTS_PER_CAMERA]
        for a, b in _EDGES:
            ax.plot(*zip(P[a], P[b], strict=True), color=colours[i], linewidth=1.5)
        ax.text(*P[0], f" {i}", color=colours[i], fontsize=8)
        ax.plot([], [], color=colours[i], label=f"{i}: {name}")
    ax.scatter([0], [0], [0], color="0.4", marker="o", s=30)
    lo, hi = np.minimum(V.min(0), 0), np.maximum(V.max(0), 0)
    mid, half = (lo + hi) / 2, max((hi - lo).max() / 2, 1e-6) * 1.05
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_zlabel("-y (up for camera 0)")
    ax.view_init(elev=25, azim=-60)
    ax.legend(loc="upper left", fontsize=7, frameon=False)
    if title:
        ax.set_title(title)

    if thumbs:
        n = len(cams)
        cols = min(n, 10)
        rows = int(np.ceil(n / cols))
        h = 0.19 / rows
        for k, name in enumerate(cams.names):
            if name not in thumbnails:  # type: ignore[operator]
                continue
            r, c = divmod(k, cols)
            tax = fig.add_axes((c / cols + 0.005, 0.2 - (r + 1) * h, 1 / cols - 0.01, h * 0.95))
            tax.imshow(thumbnails[name])  # type: ignore[index]
            tax.set_xticks([])
            tax.set_yticks([])
            for sp in tax.spines.values():
                sp.set_color(colours[k])
                sp.set_linewidth(3)
            tax.set_title(str(k), fontsize=7, color=colours[k], pad=1)

    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path
