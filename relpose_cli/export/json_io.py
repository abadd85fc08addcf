"""cams.json: the package's own, versioned camera file (DESIGN.md "File formats").

{
  "format": "relpose.cameras/2",
  "convention": "opencv world-to-camera: x_cam = R_cam_from_world @ X_world + t; ...",
  "model": {"name": ..., "sha256": ...} | null,
  "solver": {"method": ..., "iterations": ..., "samples": ..., "seed": ...} | null,
  "images": [{"name", "width", "height", "R_cam_from_world" (3x3), "t" (3), "focal",
              "confidence", optional "box" [x1, y1, x2, y2] and "box_source", optional
              "source", "translation", "camera"}, ...]
}
"box": the object box the network's crop was cut around, in displayed-photo pixels; "box_source"
says where it came from: "bboxes" | "masks" | "auto" (estimated) | "whole" (the whole image).
"source": where the rotation came from: "reconstruction" (the photos' geometry) | "two-view" (a
photo no mapper registered, within 5° of a verified two-view rotation to another placed one) |
"learned";
"translation": "object-facing" (t = (0, 0, d)) | "reconstruction" (the geometry's own, in the
same frame: the object's centre at the origin, the reconstructed cameras' mean distance d);
"camera": the camera group (one per image size and EXIF phone model; images of a group share
their intrinsics), 0-based. Version 2 added these three; version 1 files still read.
Other meta entries are kept under "meta". Other tools read these keys: keep them stable.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.cameras import Cameras
from relpose_cli.io import write_text_atomic

FORMAT = "relpose.cameras/2"
READ_FORMATS = ("relpose.cameras/1", FORMAT)
FIELD_VALUES = {"source": ("reconstruction", "two-view", "learned"),
                "translation": ("object-facing", "reconstruction")}
CONVENTION = (
    "opencv world-to-camera: x_cam = R_cam_from_world @ X_world + t; camera +X right, +Y down, "
    "+Z forward; pinhole, principal point at (width/2, height/2), focal in pixels"
)
_RESERVED = ("model", "solver")


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if hasattr(v, "detach"):
        v = v.detach().cpu().numpy()
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


ImageBox = tuple[list[float], str]  # ([x1, y1, x2, y2] in displayed pixels, source)


def _check_fields(fields: list[dict[str, Any]], n: int) -> None:
    if len(fields) != n:
        raise RelposeError(f"need one field set per camera: {n} cameras, {len(fields)} given")
    for f in fields:
        for key, value in f.items():
            if key in FIELD_VALUES and value not in FIELD_VALUES[key]:
                raise ValueError(f"cams.json {key} must be one of {FIELD_VALUES[key]}: {value!r}")
            if key == "camera" and (not isinstance(value, int) or value < 0):
                raise ValueError(f"cams.json camera must be a group index >= 0: {value!r}")
            if key not in (*FIELD_VALUES, "camera"):
                raise ValueError(f"unknown cams.json image field {key!r}")


def cameras_to_dict(cams: Cameras, boxes: list[ImageBox] | None = None,
                    fields: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The cams.json document as a dict; `boxes` (one per camera) adds "box" / "box_source",
    `fields` (one dict per camera, `export.points.geometry_cameras`) "source", "translation"
    and "camera"."""
    if boxes is not None and len(boxes) != len(cams):
        raise RelposeError(f"need one box per camera: {len(cams)} cameras, {len(boxes)} boxes")
    if fields is not None:
        _check_fields(fields, len(cams))
    images = []
    for i, name in enumerate(cams.names):
        images.append({
            "name": name,
            "width": int(cams.width[i]),
            "height": int(cams.height[i]),
            "R_cam_from_world": cams.R[i].tolist(),
            "t": cams.t[i].tolist(),
            "focal": float(cams.focal[i]),
            "confidence": float(cams.confidence[i]),
        })
        if boxes is not None:
            images[-1]["box"] = [round(float(v), 2) for v in boxes[i][0]]
            images[-1]["box_source"] = str(boxes[i][1])
        if fields is not None:
            images[-1].update(fields[i])
    meta = dict(cams.meta)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "convention": CONVENTION,
        "model": _jsonable(meta.pop("model", None)),
        "solver": _jsonable(meta.pop("solver", None)),
    }
    if meta:
        doc["meta"] = _jsonable(meta)
    doc["images"] = images
    return doc


def write_cameras(cams: Cameras, path: str | Path, boxes: list[ImageBox] | None = None,
                  fields: list[dict[str, Any]] | None = None) -> Path:
    """Write cams.json atomically (with each image's box and its source, and the per-image
    `fields`, if given)."""
    text = json.dumps(cameras_to_dict(cams, boxes, fields), indent=2, allow_nan=False)
    return write_text_atomic(path, text + "\n")


def _field(obj: dict[str, Any], key: str, where: str) -> Any:
    if key not in obj:
        raise RelposeError(f"{where}: missing field '{key}'")
    return obj[key]


def _array(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise RelposeError(f"{where} must be numbers of shape {list(shape)}") from None
    if a.shape != shape:
        raise RelposeError(f"{where} must have shape {list(shape)}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise RelposeError(f"{where} contains non-finite numbers")
    return a


def _positive(value: Any, where: str, integer: bool = False) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and abs(value) < 1e300
    if ok and integer:
        ok = float(value).is_integer()
    if not ok or not math.isfinite(value) or value <= 0:
        kind = "a positive integer" if integer else "a positive number"
        raise RelposeError(f"{where} must be {kind}, got {value!r}")
    return value


def cameras_from_dict(doc: Any, source: str = "cams.json") -> Cameras:
    """Validate a cams.json document and build Cameras; errors name the bad field."""
    if not isinstance(doc, dict):
        raise RelposeError(f"{source}: expected a JSON object")
    fmt = _field(doc, "format", source)
    if fmt not in READ_FORMATS:
        raise RelposeError(f"{source}: field 'format' is {fmt!r}, expected one of "
                           f"{', '.join(map(repr, READ_FORMATS))}")
    conv = _field(doc, "convention", source)
    if not isinstance(conv, str) or not conv.lower().startswith("opencv"):
        raise RelposeError(f"{source}: field 'convention' must describe the opencv convention")
    images = _field(doc, "images", source)
    if not isinstance(images, list) or not images:
        raise RelposeError(f"{source}: field 'images' must be a non-empty list")
    names, R, t, f, w, h, c = [], [], [], [], [], [], []
    for k, im in enumerate(images):
        where = f"{source}: images[{k}]"
        if not isinstance(im, dict):
            raise RelposeError(f"{where} must be an object")
        name = _field(im, "name", where)
        if not isinstance(name, str) or not name:
            raise RelposeError(f"{where}.name must be a non-empty string")
        if name in names:
            raise RelposeError(f"{where}.name {name!r} appears twice")
        where = f"{source}: images[{k}] ({name})"
        Rk = _array(_field(im, "R_cam_from_world", where), (3, 3), f"{where}.R_cam_from_world")
        if np.abs(Rk @ Rk.T - np.eye(3)).max() > 1e-5 or np.linalg.det(Rk) <= 0:
            raise RelposeError(f"{where}.R_cam_from_world is not a rotation matrix")
        conf = im.get("confidence", 1.0)
        if (not isinstance(conf, int | float) or isinstance(conf, bool)
                or not 0.0 <= conf <= 1.0):
            raise RelposeError(f"{where}.confidence must be a number in [0, 1], got {conf!r}")
        names.append(name)
        R.append(Rk)
        t.append(_array(_field(im, "t", where), (3,), f"{where}.t"))
        f.append(_positive(_field(im, "focal", where), f"{where}.focal"))
        w.append(int(_positive(_field(im, "width", where), f"{where}.width", integer=True)))
        h.append(int(_positive(_field(im, "height", where), f"{where}.height", integer=True)))
        c.append(float(conf))
    meta: dict[str, Any] = {}
    for key in _RESERVED:
        if doc.get(key) is not None:
            meta[key] = doc[key]
    extra = doc.get("meta")
    if isinstance(extra, dict):
        meta.update(extra)
    return Cameras(names, np.stack(R), np.stack(t), np.array(f), np.array(w), np.array(h),
                   np.array(c), meta)


def read_cameras(path: str | Path) -> Cameras:
    """Read and validate cams.json. Raises RelposeError naming the file and the bad field."""
    path = Path(path)
    if not path.is_file():
        raise RelposeError(f"cameras file not found: {path}")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RelposeError(f"{path} is not valid JSON: {e}") from None
    return cameras_from_dict(doc, source=path.name)


def read_image_boxes(path: str | Path) -> dict[str, ImageBox]:
    """The optional per-image "box" / "box_source" of a cams.json: {name: (box, source)}.

    Images without a valid box are left out (older files have none). Read after `read_cameras`,
    which validates the rest of the file.
    """
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return {}
    images = doc.get("images") if isinstance(doc, dict) else None
    out: dict[str, ImageBox] = {}
    for im in images if isinstance(images, list) else []:
        if not isinstance(im, dict) or not isinstance(im.get("name"), str):
            continue
        box = im.get("box")
        ok = (isinstance(box, list) and len(box) == 4
              and all(isinstance(v, int | float) and not isinstance(v, bool)
                      and math.isfinite(v) for v in box))
        if ok and box[2] > box[0] and box[3] > box[1]:
            out[im["name"]] = ([float(v) for v in box], str(im.get("box_source", "")))
    return out


def read_image_fields(path: str | Path) -> dict[str, dict[str, Any]]:
    """The optional per-image "source", "translation" and "camera" of a cams.json (version 2):
    {name: {field: value}} with the valid ones only (version 1 files have none). Read after
    `read_cameras`, which validates the rest of the file."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return {}
    images = doc.get("images") if isinstance(doc, dict) else None
    out: dict[str, dict[str, Any]] = {}
    for im in images if isinstance(images, list) else []:
        if not isinstance(im, dict) or not isinstance(im.get("name"), str):
            continue
        f = {k: im[k] for k, ok in FIELD_VALUES.items() if im.get(k) in ok}
        cam = im.get("camera")
        if isinstance(cam, int) and not isinstance(cam, bool) and 0 <= cam < 10**6:
            f["camera"] = cam
        out[im["name"]] = f
    return out
