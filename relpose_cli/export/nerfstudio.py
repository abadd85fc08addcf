"""nerfstudio / instant-ngp `transforms.json`.

`transform_matrix` is camera-to-world with OpenGL camera axes (+X right, +Y up, -Z forward):
c2w = inv([R | t]) @ diag(1, -1, -1, 1). Intrinsics use camera_model "OPENCV" with zero
distortion; they are global when every image shares them, per frame otherwise.
`frames[].file_path` is relative to the folder of transforms.json: `images/<name>` by default
(the nerfstudio layout), or the path to `<images_root>/<name>` when `images_root` is given.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from relpose_cli.geometry.cameras import Cameras
from relpose_cli.io import write_text_atomic

_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h")


def _intrinsics(cams: Cameras, i: int) -> dict[str, Any]:
    return {
        "fl_x": float(cams.focal[i]),
        "fl_y": float(cams.focal[i]),
        "cx": float(cams.width[i]) / 2.0,
        "cy": float(cams.height[i]) / 2.0,
        "w": int(cams.width[i]),
        "h": int(cams.height[i]),
    }


def _file_path(name: str, out_dir: Path, images_root: str | Path | None) -> str:
    if images_root is None:
        return f"images/{name}"
    root = Path(images_root)
    rel = os.path.relpath(os.path.abspath(root / name), os.path.abspath(out_dir))
    return Path(rel).as_posix()


def transforms_dict(
    cams: Cameras, out_dir: str | Path = ".", images_root: str | Path | None = None
) -> dict[str, Any]:
    """The transforms.json document for cameras written into `out_dir`."""
    c2w = cams.to_opengl_c2w()
    per = [_intrinsics(cams, i) for i in range(len(cams))]
    shared = all(p == per[0] for p in per)
    doc: dict[str, Any] = {"camera_model": "OPENCV"}
    if shared:
        doc.update(per[0])
    doc.update({"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0})
    frames = []
    for i, name in enumerate(cams.names):
        fr: dict[str, Any] = {"file_path": _file_path(name, Path(out_dir), images_root)}
        if not shared:
            fr.update(per[i])
        fr["transform_matrix"] = np.asarray(c2w[i]).tolist()
        frames.append(fr)
    doc["frames"] = frames
    return doc


def write_transforms(
    cams: Cameras, path: str | Path, images_root: str | Path | None = None
) -> Path:
    """Write transforms.json atomically; returns the path."""
    path = Path(path)
    doc = transforms_dict(cams, path.parent, images_root)
    return write_text_atomic(path, json.dumps(doc, indent=2) + "\n")
