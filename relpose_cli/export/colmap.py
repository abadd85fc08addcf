"""COLMAP sparse-model export (text, or binary through pycolmap) and a text reader.

Text model: `cameras.txt` (PINHOLE fx fy cx cy, one per image, one per camera group of cams.json
(size and phone), or one shared), `images.txt` (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME,
scalar-first unit quaternion with QW >= 0, followed by the image's 2D points, empty without the
geometry's model), `points3D.txt` (empty without it; else `export.points.triangulate`'s points
with colour, error and track). Ids are 1-based. COLMAP uses the same
world-to-camera OpenCV convention as this package, so R and t are written unchanged.
The model is written into a temporary folder beside the target and moved into place file by file,
so an interrupted export never leaves a half-written model.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.export.points import Points, points3d_text
from relpose_cli.geometry.cameras import Cameras
from relpose_cli.geometry.rotations_np import matrix_to_quaternion, quaternion_to_matrix
from relpose_cli.io import atomic_folder
from relpose_cli.log import logger

MODEL_FILES = ("cameras", "images", "points3D")


def _fmt(x: float) -> str:
    return repr(float(x))


def shared_camera_possible(cams: Cameras) -> bool:
    """True when every image has the same size and focal (so one COLMAP camera fits all)."""
    return bool(
        np.all(cams.width == cams.width[0]) and np.all(cams.height == cams.height[0])
        and np.allclose(cams.focal, cams.focal[0], rtol=1e-9, atol=0)
    )


def camera_ids(cams: Cameras, groups: list[int] | None) -> list[int]:
    """1-based COLMAP camera id of each image: one per camera group (`groups`, cams.json's
    per-image `camera`) whose images share size and focal, else one per image."""
    if groups is None or len(groups) != len(cams):
        return list(range(1, len(cams) + 1))
    ids: dict[tuple, int] = {}
    out = []
    for k, g in enumerate(groups):
        key = (g, int(cams.width[k]), int(cams.height[k]), float(cams.focal[k]))
        out.append(ids.setdefault(key, len(ids) + 1))
    return out


def colmap_text(cams: Cameras, shared_camera: bool = False, groups: list[int] | None = None,
                points: Points | None = None) -> dict[str, str]:
    """The three text files as strings: {"cameras.txt": ..., "images.txt": ..., "points3D.txt"}.

    groups: per-image camera group (one COLMAP camera each, `camera_ids`); points: the 2D points
    of every image and the 3D points (`export.points.triangulate`)."""
    for name in cams.names:
        if any(ch.isspace() for ch in name):
            raise RelposeError(f"COLMAP cannot store image names with spaces: {name!r}; rename it")
    if shared_camera and not shared_camera_possible(cams):
        raise RelposeError("--shared-camera needs every image to have the same size and focal")
    n = len(cams)
    cam_ids = [1] * n if shared_camera else camera_ids(cams, groups)
    first = {cid: cam_ids.index(cid) for cid in sorted(set(cam_ids))}
    cam_lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {len(first)}",
    ]
    for cid, i in first.items():
        f = cams.focal[i]
        cam_lines.append(
            f"{cid} PINHOLE {int(cams.width[i])} {int(cams.height[i])} {_fmt(f)} {_fmt(f)} "
            f"{_fmt(cams.width[i] / 2.0)} {_fmt(cams.height[i] / 2.0)}"
        )
    q = matrix_to_quaternion(cams.R)  # scalar first, w >= 0
    img_lines = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {n}",
    ]
    for i, name in enumerate(cams.names):
        vals = " ".join(_fmt(v) for v in (*q[i], *cams.t[i]))
        img_lines.append(f"{i + 1} {vals} {cam_ids[i]} {name}")
        img_lines.append("" if points is None else " ".join(
            f"{_fmt(x)} {_fmt(y)} {int(p)}"
            for (x, y), p in zip(points.xy[i], points.ids[i], strict=True)))
    if points is not None:
        pts = points3d_text(points)
    else:
        pts = "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, " \
              "B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n# Number of points: 0, mean track " \
              "length: 0\n"
    return {
        "cameras.txt": "\n".join(cam_lines) + "\n",
        "images.txt": "\n".join(img_lines) + "\n",
        "points3D.txt": pts,
    }


def _pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise RelposeError(
            "binary COLMAP output needs pycolmap: pip install pycolmap (or use text output)"
        ) from None
    return pycolmap


def write_colmap(
    cams: Cameras, folder: str | Path, shared_camera: bool = False, binary: bool = False,
    groups: list[int] | None = None, points: Points | None = None,
) -> Path:
    """Write a COLMAP sparse model (text, or .bin via pycolmap) into `folder`; returns it.
    groups, points: see `colmap_text`.

    Stale model files of the other kind (.bin vs .txt) in the folder are removed, since COLMAP
    prefers .bin when both exist.
    """
    folder = Path(folder)
    files = colmap_text(cams, shared_camera, groups, points)
    pycolmap = _pycolmap() if binary else None
    with atomic_folder(folder) as tmp:
        if binary:
            txt = tmp / "text"
            txt.mkdir()
            for fname, text in files.items():
                (txt / fname).write_text(text, encoding="utf-8")
            rec = pycolmap.Reconstruction(str(txt))
            shutil.rmtree(txt)
            rec.write_binary(str(tmp))
            for p in tmp.iterdir():
                if p.suffix != ".bin":
                    p.unlink()  # recent pycolmap also writes rigs.bin / frames.bin: keep them
        else:
            for fname, text in files.items():
                (tmp / fname).write_text(text, encoding="utf-8")
        written = {p.name for p in tmp.iterdir()}
    stale_ext = ".txt" if binary else ".bin"
    for stem in (*MODEL_FILES, "rigs", "frames"):
        stale = folder / (stem + stale_ext)
        if stale.name not in written and stale.exists():
            stale.unlink()
    logger.info("wrote COLMAP %s model to %s", "binary" if binary else "text", folder)
    return folder


# ---------------------------------------------------------------------------------------------
# Reading


def _data_lines(path: Path) -> list[str]:
    if not path.is_file():
        raise RelposeError(f"COLMAP model file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise RelposeError(f"{path.name} is not UTF-8 text (byte {e.start})") from None
    return [ln.rstrip("\n\r") for ln in text.splitlines()]


def _parse_cameras(path: Path) -> dict[int, tuple[int, int, float]]:
    """camera id -> (width, height, focal). Distortion parameters are dropped (logged)."""
    focal_params = {"SIMPLE_PINHOLE": 1, "PINHOLE": 2, "SIMPLE_RADIAL": 1, "RADIAL": 1,
                    "OPENCV": 2, "FULL_OPENCV": 2, "SIMPLE_RADIAL_FISHEYE": 1,
                    "RADIAL_FISHEYE": 1, "OPENCV_FISHEYE": 2}
    out = {}
    for k, ln in enumerate(_data_lines(path), 1):
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        parts = ln.split()
        try:
            cid, model, w, h = int(parts[0]), parts[1], int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except (IndexError, ValueError):
            raise RelposeError(f"{path.name} line {k}: cannot parse camera {ln!r}") from None
        if model not in focal_params:
            raise RelposeError(f"{path.name} line {k}: unsupported camera model {model}")
        nf = focal_params[model]
        if len(params) < nf + 2:
            raise RelposeError(f"{path.name} line {k}: too few parameters for {model}")
        fx = params[0]
        fy = params[1] if nf == 2 else fx
        if not (0 < w < 10**6 and 0 < h < 10**6 and 0 < fx < 1e12 and 0 < fy < 1e12):
            raise RelposeError(f"{path.name} line {k}: the image size and focal lengths must be "
                               f"positive and finite: {ln!r}")
        if cid in out:
            raise RelposeError(f"{path.name} line {k}: camera id {cid} appears twice")
        if abs(fx - fy) > 1e-6 * max(fx, fy):
            logger.warning("camera %d has fx != fy; using their mean", cid)
        if model not in ("SIMPLE_PINHOLE", "PINHOLE"):
            logger.warning("camera %d: %s distortion ignored", cid, model)
        out[cid] = (w, h, (fx + fy) / 2)
    return out


def _read_text_model(folder: Path) -> Cameras:
    cams = _parse_cameras(folder / "cameras.txt")
    path = folder / "images.txt"
    lines = _data_lines(path)
    rows = []
    k = 0
    while k < len(lines):
        ln = lines[k]
        k += 1
        if ln.lstrip().startswith("#") or not ln.strip():
            continue
        parts = ln.split(maxsplit=9)
        try:
            iid = int(parts[0])
            vals = [float(v) for v in parts[1:8]]
            cid, name = int(parts[8]), parts[9].strip()
        except (IndexError, ValueError):
            raise RelposeError(f"{path.name} line {k}: cannot parse image {ln!r}") from None
        if cid not in cams:
            raise RelposeError(f"{path.name} line {k}: unknown camera id {cid}")
        norm = float(np.linalg.norm(vals[:4]))
        if not (math.isfinite(norm) and norm > 1e-8):
            raise RelposeError(f"{path.name} line {k}: the quaternion {vals[:4]} is not a rotation")
        if not all(math.isfinite(v) for v in vals[4:]):
            raise RelposeError(f"{path.name} line {k}: the translation {vals[4:]} is not finite")
        if any(r[0] == iid or r[3] == name for r in rows):
            raise RelposeError(f"{path.name} line {k}: image id {iid} or name {name!r} appears "
                               "twice")
        vals[:4] = [v / norm for v in vals[:4]]
        rows.append((iid, vals, cid, name))
        k += 1  # the POINTS2D line that follows every image line
    if not rows:
        raise RelposeError(f"{path} lists no images")
    rows.sort(key=lambda r: r[0])
    q = np.array([r[1][:4] for r in rows], np.float64)  # w, x, y, z
    R = quaternion_to_matrix(q)
    t = np.array([r[1][4:] for r in rows])
    w = np.array([cams[r[2]][0] for r in rows])
    h = np.array([cams[r[2]][1] for r in rows])
    f = np.array([cams[r[2]][2] for r in rows])
    return Cameras([r[3] for r in rows], R, t, f, w, h, np.ones(len(rows)),
                   {"source": f"colmap:{folder}"})


def read_colmap(folder: str | Path) -> Cameras:
    """Read a COLMAP sparse model folder (text; binary too when pycolmap is installed)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RelposeError(f"COLMAP model folder not found: {folder}")
    if (folder / "images.txt").is_file():
        return _read_text_model(folder)
    if (folder / "images.bin").is_file():
        pycolmap = _pycolmap()
        with tempfile.TemporaryDirectory() as tmp:
            try:
                pycolmap.Reconstruction(str(folder)).write_text(tmp)
            except Exception as e:  # pycolmap raises plain RuntimeError / ValueError
                raise RelposeError(f"cannot read COLMAP model {folder}: {e}") from None
            cams = _read_text_model(Path(tmp))
        cams.meta["source"] = f"colmap:{folder}"
        return cams
    raise RelposeError(f"{folder} holds no COLMAP model (images.txt or images.bin)")
