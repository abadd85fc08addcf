"""The geometry's own sparse model, kept for the exports' points: cameras, poses, 2D points and
coloured 3D points of the photos the reconstruction registered.

It lives beside cams.json as `<stem>.sparse/` (`sparse_path`), a COLMAP text model in the
photos' own names and pixels (as displayed), with the mapper's own cameras (SIMPLE_RADIAL: one
focal and one radial term per size and phone) and poses in its own frame and scale. cams.json
holds the final cameras; `export.points` triangulates the model's tracks with them.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.rotations_np import matrix_to_quaternion
from relpose_cli.io import atomic_folder

SUFFIX = ".sparse"


@dataclass
class SparseImage:
    """One registered photo: camera (model name, width, height, params in photo pixels), pose in
    the model's frame (x_cam = R @ X + t), 2D points (n, 2) in COLMAP pixels (top-left pixel
    centre at (0.5, 0.5)) and the 3D point id of each (-1: none)."""

    name: str
    camera: tuple[str, int, int, tuple[float, ...]]
    R: np.ndarray
    t: np.ndarray
    xy: np.ndarray
    point3D: np.ndarray


@dataclass
class SparseModel:
    """images: the registered photos; points: id -> (xyz (3,), rgb (3,) uint8, error px,
    track [(position in `images`, 2D point index), ...])."""

    images: list[SparseImage] = field(default_factory=list)
    points: dict[int, tuple[np.ndarray, np.ndarray, float, list[tuple[int, int]]]] = field(
        default_factory=dict)

    def names(self) -> list[str]:
        return [im.name for im in self.images]


def _scaled_params(model: str, params: Sequence[float], sx: float, sy: float
                   ) -> tuple[float, ...]:
    """Camera params in staged pixels -> photo pixels (focal by the mean factor, the principal
    point per axis; distortion terms are in normalised coordinates and stay)."""
    p = [float(v) for v in params]
    if sx == 1.0 and sy == 1.0:
        return tuple(p)
    s = (sx + sy) / 2
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        p[0], p[1], p[2] = p[0] * s, p[1] * sx, p[2] * sy
    elif model in ("PINHOLE", "OPENCV", "FULL_OPENCV"):
        p[0], p[1], p[2], p[3] = p[0] * sx, p[1] * sy, p[2] * sx, p[3] * sy
    else:
        raise RelposeError(f"cannot rescale a {model} camera")
    return tuple(p)


def sparse_from_pycolmap(rec, images_dir: Path | None, index: dict[str, int],
                         paths: Sequence[Path] | None = None,
                         scales: Sequence[tuple[float, float]] | None = None) -> SparseModel:
    """A pycolmap Reconstruction -> SparseModel. index: the model's image names -> photo index;
    paths: the photos (their names replace the model's; None keeps the model's names); scales:
    photo pixels per model pixel per photo index. images_dir: where the model's images are, to
    colour the points (None: keep the model's colours)."""
    if images_dir is not None:
        rec.extract_colors_for_all_images(str(images_dir))
    out = SparseModel()
    position: dict[int, int] = {}
    for image_id in sorted(rec.images, key=lambda i: index.get(rec.images[i].name, i)):
        im = rec.images[image_id]
        if not im.has_pose or im.name not in index:
            continue
        k = index[im.name]
        sx, sy = scales[k] if scales is not None else (1.0, 1.0)
        cam = im.camera
        model = cam.model.name
        size = (round(cam.width * sx), round(cam.height * sy))
        pose = im.cam_from_world()
        pts = im.points2D
        xy = np.array([p.xy for p in pts], np.float64).reshape(-1, 2) * [sx, sy]
        ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in pts], np.int64)
        position[image_id] = len(out.images)
        out.images.append(SparseImage(
            Path(paths[k]).name if paths is not None else im.name,
            (model, size[0], size[1], _scaled_params(model, cam.params, sx, sy)),
            np.asarray(pose.rotation.matrix(), np.float64),
            np.asarray(pose.translation, np.float64), xy, ids))
    for pid, pt in rec.points3D.items():
        track = [(position[e.image_id], int(e.point2D_idx)) for e in pt.track.elements
                 if e.image_id in position]
        out.points[int(pid)] = (np.asarray(pt.xyz, np.float64),
                                np.asarray(pt.color, np.uint8), float(pt.error), track)
    return out


def sparse_path(cameras_json: str | Path) -> Path:
    """Where the sparse model of a cams.json is kept: `cams.json` -> `cams.sparse/`."""
    p = Path(cameras_json)
    return p.with_suffix(SUFFIX) if p.suffix else p.with_name(p.name + SUFFIX)


def _fmt(v: float) -> str:
    return repr(float(v))


def sparse_text(model: SparseModel) -> dict[str, str]:
    """The model as COLMAP text files: one camera per distinct (model, size, params)."""
    cam_ids: dict[tuple, int] = {}
    for im in model.images:
        cam_ids.setdefault(im.camera, len(cam_ids) + 1)
    cams = ["# Camera list with one line of data per camera:",
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]", f"# Number of cameras: {len(cam_ids)}"]
    cams += [f"{cid} {m} {w} {h} " + " ".join(_fmt(v) for v in p)
             for (m, w, h, p), cid in cam_ids.items()]
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(model.images)}"]
    if model.images:
        q = matrix_to_quaternion(np.stack([im.R for im in model.images]))
    for k, im in enumerate(model.images):
        if any(ch.isspace() for ch in im.name):
            raise RelposeError(f"COLMAP cannot store image names with spaces: {im.name!r}")
        lines.append(f"{k + 1} " + " ".join(_fmt(v) for v in (*q[k], *im.t))
                     + f" {cam_ids[im.camera]} {im.name}")
        xs, ys = np.asarray(im.xy, np.float64).reshape(-1, 2).T.tolist()  # repr of floats
        lines.append(" ".join(f"{x!r} {y!r} {i}" for x, y, i in
                              zip(xs, ys, np.asarray(im.point3D).tolist(), strict=True)))
    pts = ["# 3D point list with one line of data per point:",
           "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
           f"# Number of points: {len(model.points)}"]
    for pid, (xyz, rgb, err, track) in sorted(model.points.items()):
        pts.append(f"{pid} " + " ".join(map(repr, np.asarray(xyz, np.float64).tolist())) + " "
                   + " ".join(map(str, np.asarray(rgb).astype(int).tolist()))
                   + f" {_fmt(err)} " + " ".join(f"{a + 1} {b}" for a, b in track))
    return {"cameras.txt": "\n".join(cams) + "\n", "images.txt": "\n".join(lines) + "\n",
            "points3D.txt": "\n".join(pts) + "\n"}


def write_sparse(model: SparseModel, folder: str | Path) -> Path:
    """Write the model as a COLMAP text model into `folder` (atomically); returns it."""
    folder = Path(folder)
    with atomic_folder(folder) as tmp:
        for name, text in sparse_text(model).items():
            (tmp / name).write_text(text, encoding="utf-8")
    return folder


def keep_sparse(model: SparseModel | None, cameras_json: str | Path) -> Path | None:
    """Keep the reconstruction's model beside cams.json (`sparse_path`), or remove a stale one
    from an earlier run when there is none (or it registered no image); returns the folder."""
    folder = sparse_path(cameras_json)
    if model is None or not model.images:
        if folder.is_dir() and (folder / "images.txt").is_file():
            shutil.rmtree(folder)
        return None
    return write_sparse(model, folder)


def read_sparse(folder: str | Path) -> SparseModel:
    """Read a kept sparse model (COLMAP text or binary, through pycolmap)."""
    folder = Path(folder)
    try:
        import pycolmap

        rec = pycolmap.Reconstruction(str(folder))
    except ImportError:
        raise RelposeError("reading the geometry's points needs pycolmap") from None
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError / ValueError
        raise RelposeError(f"cannot read the sparse model {folder}: {e}") from None
    names = {im.name: k for k, im in enumerate(sorted(rec.images.values(),
                                                      key=lambda im: im.image_id))}
    return sparse_from_pycolmap(rec, None, names)
