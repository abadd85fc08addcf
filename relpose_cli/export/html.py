"""The viewer page: a self-contained, offline HTML file of the cameras (`export --to html`,
`solve --html`).

One file, no network: the page (`viewer.html`, a Canvas 2D projection written by hand) with the
data as inline JSON. Each camera's photo lies on its image plane (affine-mapped triangles), in
the colour of where its rotation came from (cams.json `source`), dashed where its position is
an object-facing guess; the reconstruction's points and the ground truth's grey frusta can be
toggled. The world is shown with -Y up (image up for camera 0), like the PNG plot.
"""

from __future__ import annotations

import base64
import html as html_lib
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relpose_cli.export.ply import VERTS_PER_CAMERA, default_scale, frusta_mesh
from relpose_cli.geometry.cameras import Cameras, describe_focal
from relpose_cli.io import write_text_atomic

PAGE = Path(__file__).with_name("viewer.html")
MAX_POINTS = 50_000
THUMB_SIDE = 256
_PLOT_AXES = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # world (x, y, z) -> (x, z, -y)


@dataclass
class PageInputs:
    """What the page shows beside the frusta, each part optional.

    thumbnails: {name: (h, w, 3) uint8 photo}; boxes: {name: ([x1, y1, x2, y2] in photo
    pixels, box source)}; fields: cams.json's per-image "source" / "translation"; cloud: the
    reconstruction's points (P, 3) in the cameras' world frame and their colours (P, 3) uint8;
    truth: {name: true R_cam_from_world}, any world frame; focal_source: cams.json's."""

    thumbnails: Mapping[str, np.ndarray] = field(default_factory=dict)
    boxes: Mapping[str, tuple[Sequence[float], str]] = field(default_factory=dict)
    fields: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    cloud: tuple[np.ndarray, np.ndarray] | None = None
    truth: Mapping[str, np.ndarray] = field(default_factory=dict)
    truth_focal: Mapping[str, float] = field(default_factory=dict)
    focal_source: str | None = None


def check_thumb(px: int) -> int:
    """The page's photo size (px on the long side), or a RelposeError for one too small."""
    from relpose_cli.errors import RelposeError

    if px < 16:
        raise RelposeError(f"--thumb must be at least 16 px, got {px}")
    return px


def _thumb_uri(image: np.ndarray, quality: int = 80) -> str:
    """An (h, w, 3) uint8 thumbnail as a base64 JPEG data URI (keeps the page one file)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="JPEG", quality=quality)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _frusta(cams: Cameras, scale: float) -> np.ndarray:
    """(N, 8, 3) frustum points in plot axes: apex, image corners TL TR BR BL, up triangle."""
    V, _, _ = frusta_mesh(cams, scale, centre_marker=False)
    return (V @ _PLOT_AXES.T).reshape(len(cams), VERTS_PER_CAMERA, 3)


def aligned_truth(cams: Cameras, truth: Mapping[str, np.ndarray],
                  focal: Mapping[str, float] | None = None
                  ) -> tuple[Cameras | None, np.ndarray, dict[float, float] | None]:
    """The true cameras in the estimate's frame: (cameras of the names with a truth, each
    rotated by the one rotation about the object centre that best fits the estimate and at its
    estimate's distance; their rotation errors in degrees; pairwise Acc@15 / 30, or None)."""
    from scipy.spatial.transform import Rotation

    from relpose_cli.geometry.rotations_np import relative_errors_deg

    keep = [k for k, n in enumerate(cams.names) if n in truth]
    if not keep:
        return None, np.zeros(0), None
    R_est = cams.R[keep]
    R_gt = np.stack([np.asarray(truth[cams.names[k]], np.float64) for k in keep])
    # R_gt A ≈ R_est for the world rotation A: the chordal mean of R_gtᵀ R_est fits it best
    A = Rotation.from_matrix(np.swapaxes(R_gt, 1, 2) @ R_est).mean().as_matrix()
    R_true = R_gt @ A
    cos = (np.trace(np.swapaxes(R_true, 1, 2) @ R_est, axis1=1, axis2=2) - 1) / 2
    errors = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    d = np.linalg.norm(cams.centres()[keep], axis=1)
    names = [cams.names[k] for k in keep]
    f = [float((focal or {}).get(n, cams.focal[k])) for n, k in zip(names, keep, strict=True)]
    true = Cameras(names, R_true, np.stack([np.zeros_like(d), np.zeros_like(d), d], 1), f,
                   cams.width[keep], cams.height[keep], np.ones(len(keep)))
    acc = None
    if len(keep) >= 2:
        rel = relative_errors_deg(R_est, R_gt)
        acc = {t: float(np.mean(rel < t)) for t in (15, 30)}  # strictly, as metrics.accuracy
    return true, errors, acc


def _cloud(xyz: np.ndarray, rgb: np.ndarray) -> dict:
    """The points as base64 little-endian float32 (plot axes) and uint8 colours, at most
    MAX_POINTS of them (an even, seeded subsample)."""
    xyz, rgb = np.asarray(xyz, np.float64).reshape(-1, 3), np.asarray(rgb, np.uint8).reshape(-1, 3)
    dropped = max(0, len(xyz) - MAX_POINTS)
    if dropped:
        pick = np.sort(np.random.default_rng(0).choice(len(xyz), MAX_POINTS, replace=False))
        xyz, rgb = xyz[pick], rgb[pick]
    flat = (xyz @ _PLOT_AXES.T).astype("<f4").tobytes()
    return {"xyz": base64.b64encode(flat).decode("ascii"),
            "rgb": base64.b64encode(rgb.tobytes()).decode("ascii"), "dropped": dropped}


def _box(cams: Cameras, i: int, box: Sequence[float]) -> list[float]:
    """A box in photo pixels -> fractions of the photo, clipped to it."""
    w, h = float(cams.width[i]), float(cams.height[i])
    x1, y1, x2, y2 = (float(v) for v in box)
    return [round(max(0.0, x1 / w), 4), round(max(0.0, y1 / h), 4),
            round(min(1.0, x2 / w), 4), round(min(1.0, y2 / h), 4)]


def viewer_data(cams: Cameras, scale: float | None = None, inputs: PageInputs | None = None,
                title: str = "relpose cameras") -> dict:
    """The JSON the page embeds: per camera its name, rotation `source`, `translation`,
    confidence and 8 frustum points in plot axes (x, z, -y), with "thumb" (data URI), "box"
    (fractions of the photo), "box_source", "truth" (8 points) and "error" (degrees) where known;
    "cloud" the points, "acc" the pairwise Acc@15 / 30; the view orbits "centre", and "radius"
    about it bounds the scene."""
    inp = inputs or PageInputs()
    s = default_scale(cams) if scale is None else float(scale)
    P = _frusta(cams, s)
    true, errors, acc = aligned_truth(cams, inp.truth, inp.truth_focal)
    T = dict(zip(true.names, _frusta(true, s), strict=True)) if true is not None else {}
    err = dict(zip(true.names, errors.tolist(), strict=True)) if true is not None else {}
    cams_out = []
    for i, name in enumerate(cams.names):
        f = inp.fields.get(name, {})
        c: dict[str, Any] = {"name": name, "source": f.get("source"),
                             "translation": f.get("translation"),
                             "confidence": float(cams.confidence[i]),
                             "points": np.round(P[i], 6).tolist()}
        if name in inp.thumbnails:
            c["thumb"] = _thumb_uri(inp.thumbnails[name])
        if name in inp.boxes:
            c["box"], c["box_source"] = _box(cams, i, inp.boxes[name][0]), inp.boxes[name][1]
        if name in T:
            c["truth"], c["error"] = np.round(T[name], 6).tolist(), round(err[name], 3)
        cams_out.append(c)
    pts = np.concatenate([P.reshape(-1, 3)] + ([np.stack(list(T.values())).reshape(-1, 3)]
                                               if T else []))
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2  # the view orbits the frusta's middle
    return {"title": title, "focal": describe_focal(cams.focal, inp.focal_source),
            "acc": acc, "centre": np.round(centre, 6).tolist(),
            "radius": float(max(np.linalg.norm(pts - centre, axis=1).max(), 1e-6)),
            "cloud": _cloud(*inp.cloud) if inp.cloud is not None and len(inp.cloud[0]) else None,
            "cams": cams_out}


def write_html(cams: Cameras, path: str | Path, scale: float | None = None,
               title: str = "relpose cameras", inputs: PageInputs | None = None) -> Path:
    """Write the viewer page (atomically); returns the path."""
    data = json.dumps(viewer_data(cams, scale, inputs, title)).replace("</", "<\\/")
    page = PAGE.read_text(encoding="utf-8")
    page = page.replace("__TITLE__", html_lib.escape(title)).replace("__DATA__", data)
    return write_text_atomic(path, page)


def _truth_file(root: Path | None, source: Path | None) -> Path | None:
    """The set folder's cameras_gt.json: in the photos' folder (or above its images/), else
    beside cams.json."""
    from relpose_cli.data.folder import GT_FILE

    places = []
    if root is not None:
        places += [root, root.parent] if root.name == "images" else [root]
    if source is not None:
        places.append(source.parent)
    return next((p / GT_FILE for p in places if (p / GT_FILE).is_file()), None)


def _model_points(cams: Cameras, source: Path, fields: Mapping[str, Mapping[str, Any]]
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """The points of the model kept beside cams.json `source`, triangulated with its cameras
    as `export --to colmap` does (so in cams.json's frame), or None with one warning line where
    reconstructed cameras lack their model or it does not match."""
    from relpose_cli.errors import RelposeError
    from relpose_cli.export.points import colmap_extras
    from relpose_cli.inference.sparse_model import sparse_path
    from relpose_cli.log import logger

    if not sparse_path(source).is_dir():
        if any(f.get("translation") == "reconstruction" for f in fields.values()):
            logger.warning("the page has no points: the reconstruction's model %s is missing",
                           sparse_path(source))
        return None
    try:
        _, pts = colmap_extras(cams, source, True)
    except RelposeError as e:
        logger.warning("the page has no points: %s", e)
        return None
    if pts is None or not pts.points:
        return None
    return (np.stack([p[0] for p in pts.points.values()]),
            np.stack([p[1] for p in pts.points.values()]))


def _truth(cams: Cameras, path: Path, asked: bool
           ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """({name: true R}, {name: true focal at the estimate's image size}) from a cameras_gt.json;
    a bad file is the command's error where it was `asked` for, else one warning line."""
    from relpose_cli.data.folder import read_gt
    from relpose_cli.errors import RelposeError
    from relpose_cli.log import logger

    try:
        true = read_gt(path, cams.names)
    except RelposeError as e:
        if asked:
            raise
        logger.warning("the page has no ground truth: %s", e)
        return {}, {}
    width = dict(zip(cams.names, cams.width.tolist(), strict=True))
    return ({n: c.R for n, c in true.items()},
            {n: float(c.K[0, 0]) * width[n] / c.width for n, c in true.items()})


def page_inputs(cams: Cameras, source: Path | None, images_root: Path | None,
                gt: Path | None = None, thumb: int = THUMB_SIDE, points: bool = True
                ) -> PageInputs:
    """Everything the page can show, read from disk: the photos (from `images_root`, else beside
    the cams.json `source`), its boxes, fields and the points of its kept model, the ground
    truth (`gt`, else the set folder's). What is missing or does not match is left out with one
    warning line (a bad `gt` is an error); no model beside a cams.json without reconstructed
    cameras is no loss, and says nothing."""
    from relpose_cli.export.json_io import read_image_boxes, read_image_fields
    from relpose_cli.export.plots import load_thumbnails
    from relpose_cli.log import logger

    inp = PageInputs(focal_source=(cams.meta.get("solver") or {}).get("focal_source"))
    is_json = source is not None and source.is_file()
    if is_json:
        inp.boxes, inp.fields = read_image_boxes(source), read_image_fields(source)
        if points:
            inp.cloud = _model_points(cams, source, inp.fields)
    root = images_root if images_root is not None else (source.parent if is_json else None)
    if root is not None:
        inp.thumbnails = load_thumbnails(cams, root, max_side=thumb)
    if len(inp.thumbnails) < len(cams):
        logger.warning("%d of %d cameras have no photo%s: drawn without (see --images-root)",
                       len(cams) - len(inp.thumbnails), len(cams),
                       f" in {root}" if root is not None else "")
    found = gt if gt is not None else _truth_file(root, source if is_json else None)
    if found is not None:
        inp.truth, inp.truth_focal = _truth(cams, found, asked=gt is not None)
    return inp
