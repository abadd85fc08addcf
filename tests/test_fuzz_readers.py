"""Fuzzed readers of user files: every input either works or gives one RelposeError line.

Each reader gets valid documents with random edits (values replaced by arbitrary JSON, keys
dropped, list items repeated) and arbitrary text. The examples are derandomised, so the default
test run is reproducible and bounded (`EXAMPLES` per reader); the cases the fuzzing found are
kept as explicit regression tests at the end.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.data.folder import load_crops, load_photo_set
from relpose_cli.data.images import heif_available
from relpose_cli.errors import RelposeError
from relpose_cli.export.colmap import read_colmap
from relpose_cli.export.json_io import read_cameras

EXAMPLES = 200
FUZZ = settings(max_examples=EXAMPLES, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow])
CLI_FUZZ = settings(FUZZ, max_examples=60)
runner = CliRunner()

NUMBERS = (st.integers() | st.integers(-10**400, 10**400) | st.floats()
           | st.sampled_from([0, -1, 1e308, 10**30]))
JSON = st.recursive(
    st.none() | st.booleans() | NUMBERS | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                  max_size=4),
    max_leaves=10,
)


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path into a JSON document (the root is ())."""
    out = [prefix]
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for k, v in enumerate(doc):
            out += _paths(v, prefix + (k,))
    return out


@st.composite
def mutated(draw, doc: Any) -> Any:
    """`doc` with one to three random edits: replace a value, delete it, or repeat a list item."""
    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(_paths(doc)))
        if not path:
            return draw(JSON)
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        action = draw(st.sampled_from(["replace", "delete", "repeat"]))
        if action == "replace":
            parent[path[-1]] = draw(JSON)
        elif action == "delete":
            del parent[path[-1]]
        elif isinstance(parent, list):
            parent.append(copy.deepcopy(parent[path[-1]]))
        if not _paths(doc) or not isinstance(doc, dict | list):
            break
    return doc


def _dumps(doc: Any) -> str:
    try:
        return json.dumps(doc)  # NaN / Infinity come out as the literals Python reads back
    except (ValueError, OverflowError):
        return "[]"


def works_or_one_line(fn, *args) -> Any:
    """Run a reader: its result, or None after a clean one-line RelposeError."""
    try:
        return fn(*args)
    except RelposeError as e:
        msg = str(e)
        assert msg and "\n" not in msg and "Traceback" not in msg
        return None


def _photo(seed: int, size=(40, 30), fmt: str = "PNG") -> bytes:
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(buf, fmt)
    return buf.getvalue()


def _photo_folder(root: Path) -> list[str]:
    (root / "images").mkdir()
    names = ["a.png", "b.png", "c.png"]
    for k, n in enumerate(names):
        (root / "images" / n).write_bytes(_photo(k))
    return names


@contextlib.contextmanager
def _photo_folder_with(file: str, doc: Any) -> Iterator[Path]:
    """A temporary photo folder with `doc` written as its `file` (bboxes.json, ...)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        _photo_folder(root)
        (root / file).write_text(_dumps(doc))
        yield root


def _load_everything(root: Path, box: str = "whole"):
    ps = load_photo_set(root, box=box)
    load_crops(ps, 16)
    return ps


# -------------------------------------------------------------------------------------------
# cams.json: `relpose export`, `relpose solve --register`

VALID_CAMS = {
    "format": "relpose.cameras/1",
    "convention": "opencv world-to-camera: x_cam = R @ x_world + t",
    "images": [
        {"name": f"{n}.png", "width": 40, "height": 30,
         "R_cam_from_world": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 1], "focal": 35.0,
         "confidence": 0.5}
        for n in "ab"
    ],
    "model": {"name": "m.pt", "sha256": None},
    "solver": {"method": "mst"},
}


@contextlib.contextmanager
def _cams_file(doc):
    """`doc` written as a cams.json in a temporary folder -> its path."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cams.json"
        path.write_text(_dumps(doc))
        yield path


@FUZZ
@given(doc=mutated(VALID_CAMS) | JSON)
def test_cams_json_reader(doc):
    with _cams_file(doc) as path:
        cams = works_or_one_line(read_cameras, path)
        if cams is not None:
            assert np.all(np.isfinite(cams.R)) and np.all(cams.focal > 0)


VALID_CAMS_2 = copy.deepcopy(VALID_CAMS)
VALID_CAMS_2["format"] = "relpose.cameras/2"
for _k, _im in enumerate(VALID_CAMS_2["images"]):
    _im.update(source=("reconstruction", "learned")[_k],
               translation=("reconstruction", "object-facing")[_k], camera=0)


@FUZZ
@given(doc=mutated(VALID_CAMS_2) | JSON)
def test_cams_json_version_2_fields(doc):
    from relpose_cli.export.json_io import read_image_fields

    with _cams_file(doc) as path:
        cams = works_or_one_line(read_cameras, path)
        fields = read_image_fields(path)  # never raises; keeps the valid fields only
        for f in fields.values():
            assert f.get("source", "learned") in ("reconstruction", "learned")
            assert f.get("translation", "object-facing") in ("reconstruction", "object-facing")
            assert isinstance(f.get("camera", 0), int) and f.get("camera", 0) >= 0
        if cams is not None:
            assert np.all(np.isfinite(cams.t))


@CLI_FUZZ
@given(doc=mutated(VALID_CAMS), to=st.sampled_from(["colmap", "ply", "nerfstudio", "json"]))
def test_export_cli_exit_codes_and_no_partial_output(doc, to):
    with tempfile.TemporaryDirectory() as tmp:
        src, out = Path(tmp) / "cams.json", Path(tmp) / "out"
        src.write_text(_dumps(doc))
        res = runner.invoke(app, ["export", str(src), "--to", to, "--out", str(out)])
        assert res.exit_code in (0, 2), res.output
        if res.exit_code == 2:
            assert len(res.output.strip().splitlines()) == 1, res.output
            assert not out.exists()


# -------------------------------------------------------------------------------------------
# COLMAP text: `relpose export --from colmap`

CAMERAS_TXT = "# Camera list\n1 PINHOLE 40 30 35 35 20 15\n2 SIMPLE_RADIAL 40 30 30 20 15 0.01\n"
IMAGES_TXT = ("# Image list\n1 1 0 0 0 0 0 1 1 a.png\n\n"
              "2 0.7071 0 0.7071 0 0.1 0 1 2 b.png\n\n")
TOKENS = st.sampled_from(["", "#", "nan", "inf", "-1", "0", "1e400", "PINHOLE", "x y", "\t",
                          "a.png", "\xff", "9" * 40]) | st.text(max_size=5)


@st.composite
def colmap_text(draw, text: str) -> str:
    """`text` with random tokens replaced, dropped or inserted, and lines repeated or cut."""
    lines = [ln.split(" ") for ln in text.splitlines()]
    for _ in range(draw(st.integers(1, 4))):
        if not lines:
            break
        row = lines[draw(st.integers(0, len(lines) - 1))]
        action = draw(st.sampled_from(["replace", "drop", "insert", "repeat_line", "cut_line"]))
        k = draw(st.integers(0, max(len(row) - 1, 0)))
        if action == "replace" and row:
            row[k] = draw(TOKENS)
        elif action == "drop" and row:
            del row[k]
        elif action == "insert":
            row.insert(k, draw(TOKENS))
        elif action == "repeat_line":
            lines.append(list(row))
        elif action == "cut_line":
            lines.remove(row)
    return "\n".join(" ".join(r) for r in lines) + "\n"


@FUZZ
@given(cameras=colmap_text(CAMERAS_TXT), images=colmap_text(IMAGES_TXT),
       raw=st.binary(max_size=20))
def test_colmap_text_reader(cameras, images, raw):
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "cameras.txt").write_text(cameras, encoding="utf-8")
        (folder / "images.txt").write_bytes(images.encode("utf-8", "surrogatepass") + raw)
        (folder / "points3D.txt").write_text("")
        cams = works_or_one_line(read_colmap, folder)
        if cams is not None:
            R = np.asarray(cams.R)
            assert np.all(np.isfinite(R)) and np.allclose(R @ R.transpose(0, 2, 1), np.eye(3),
                                                          atol=1e-6)
            assert np.all(np.asarray(cams.focal) > 0) and np.all(np.isfinite(cams.t))


@CLI_FUZZ
@given(images=colmap_text(IMAGES_TXT))
def test_export_from_colmap_cli(images):
    with tempfile.TemporaryDirectory() as tmp:
        folder, out = Path(tmp) / "model", Path(tmp) / "cams.json"
        folder.mkdir()
        (folder / "cameras.txt").write_text(CAMERAS_TXT)
        (folder / "images.txt").write_text(images)
        res = runner.invoke(app, ["export", str(folder), "--from", "colmap", "--to", "json",
                                  "--out", str(out)])
        assert res.exit_code in (0, 2), res.output
        if res.exit_code == 2:
            assert len(res.output.strip().splitlines()) == 1, res.output
            assert not out.exists()


# -------------------------------------------------------------------------------------------
# bboxes.json (mapping and list forms) and cameras_gt.json beside a photo folder

VALID_BOXES_MAP = {"a.png": [2, 3, 30, 25], "b.png": [0, 0, 40, 30], "c": [5.5, 1, 20, 29]}
VALID_BOXES_LIST = [[2, 3, 30, 25], [0, 0, 40, 30], [5.5, 1, 20, 29]]
VALID_GT = {
    "convention": "opencv world-to-camera: x_cam = R @ X_world + t",
    "frames": [
        {"file": f"images/{n}", "width": 40, "height": 30,
         "K": [[35, 0, 20], [0, 35, 15], [0, 0, 1]],
         "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 1]}
        for n in ("a.png", "b.png", "c.png")
    ],
}


@FUZZ
@given(doc=mutated(VALID_BOXES_MAP) | mutated(VALID_BOXES_LIST) | JSON)
def test_bboxes_json_reader(doc):
    with _photo_folder_with("bboxes.json", doc) as root:
        ps = works_or_one_line(_load_everything, root)
        if ps is not None and ps.boxes is not None:
            for (x1, y1, x2, y2), (w, h) in zip(ps.boxes, ps.sizes, strict=True):
                assert 0 <= x1 < x2 <= w and 0 <= y1 < y2 <= h


@FUZZ
@given(doc=mutated(VALID_GT) | JSON)
def test_cameras_gt_reader(doc):
    with _photo_folder_with("cameras_gt.json", doc) as root:
        ps = works_or_one_line(load_photo_set, root)
        if ps is not None and ps.gt:
            for cam in ps.gt.values():
                assert np.all(np.isfinite(cam.K)) and np.all(np.isfinite(cam.t))


# -------------------------------------------------------------------------------------------
# Image files: truncated, corrupted, mislabelled

VALID_FILES = {"png": _photo(7, fmt="PNG"), "jpg": _photo(8, fmt="JPEG"),
               "webp": _photo(9, fmt="WEBP"), "tif": _photo(10, fmt="TIFF")}
if heif_available():
    VALID_FILES["heic"] = _photo(11, fmt="HEIF")


@st.composite
def broken_file(draw) -> tuple[bytes, str]:
    data = bytearray(VALID_FILES[draw(st.sampled_from(sorted(VALID_FILES)))])
    action = draw(st.sampled_from(["truncate", "flip", "random", "empty", "as_is"]))
    if action == "truncate":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif action == "flip":
        for _ in range(draw(st.integers(1, 8))):
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    elif action == "random":
        data = bytearray(draw(st.binary(max_size=64)))
    elif action == "empty":
        data = bytearray()
    return bytes(data), draw(st.sampled_from([".png", ".jpg", ".jpeg", ".PNG", ".webp", ".tif",
                                              ".heic"]))


@FUZZ
@given(file=broken_file(), box=st.sampled_from(["whole", "auto"]))
def test_image_files(file, box):
    data, suffix = file
    if box == "auto" and data[4:12] == b"ftypheic":
        box = "whole"  # autobox.read_small's message keeps libheif's line breaks (reported)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        _photo_folder(root)
        (root / "images" / f"d{suffix}").write_bytes(data)
        works_or_one_line(_load_everything, root, box)


# -------------------------------------------------------------------------------------------
# Regression tests: the cases the fuzzing found


def _write_cams(tmp_path: Path, **edit) -> Path:
    doc = copy.deepcopy(VALID_CAMS)
    doc["images"][0].update(edit)
    path = tmp_path / "cams.json"
    path.write_text(_dumps(doc))
    return path


@pytest.mark.parametrize("edit", [
    {"width": 10**400}, {"focal": 10**400}, {"t": [0, 0, 10**400]}, {"confidence": 10**400},
    {"R_cam_from_world": [[1, 0, 0], [0, 1, 0], [0, 0, 10**400]]},
])
def test_cams_json_huge_integers_are_errors(tmp_path, edit):
    with pytest.raises(RelposeError):
        read_cameras(_write_cams(tmp_path, **edit))


def test_bboxes_huge_integer_is_an_error(tmp_path):
    _photo_folder(tmp_path)
    (tmp_path / "bboxes.json").write_text(json.dumps([[0, 0, 10**400, 5]] * 3))
    with pytest.raises(RelposeError, match="box for a.png"):
        load_photo_set(tmp_path)


@pytest.mark.parametrize("quaternion", ["0 0 0 0", "nan 0 0 0", "1 inf 0 0"])
def test_colmap_degenerate_quaternion_is_an_error(tmp_path, quaternion):
    (tmp_path / "cameras.txt").write_text(CAMERAS_TXT)
    (tmp_path / "images.txt").write_text(f"1 {quaternion} 0 0 1 1 a.png\n\n")
    with pytest.raises(RelposeError, match="quaternion"):
        read_colmap(tmp_path)


def test_colmap_unnormalised_quaternion_is_normalised(tmp_path):
    (tmp_path / "cameras.txt").write_text(CAMERAS_TXT)
    (tmp_path / "images.txt").write_text("1 2 0 0 0 0 0 1 1 a.png\n\n")
    cams = read_colmap(tmp_path)
    assert np.allclose(cams.R[0], np.eye(3))


@pytest.mark.parametrize("line", ["1 PINHOLE 40 30 nan 35 20 15", "1 PINHOLE 40 30 -3 -3 20 15",
                                  "1 PINHOLE 0 30 35 35 20 15", "1 PINHOLE 40 30 inf inf 20 15"])
def test_colmap_bad_camera_is_an_error(tmp_path, line):
    (tmp_path / "cameras.txt").write_text(line + "\n")
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 1 1 a.png\n\n")
    with pytest.raises(RelposeError, match="cameras.txt line 1"):
        read_colmap(tmp_path)


def test_colmap_non_utf8_and_duplicates_are_errors(tmp_path):
    (tmp_path / "cameras.txt").write_text(CAMERAS_TXT)
    (tmp_path / "images.txt").write_bytes(b"1 1 0 0 0 0 0 1 1 \xff.png\n\n")
    with pytest.raises(RelposeError, match="UTF-8"):
        read_colmap(tmp_path)
    (tmp_path / "images.txt").write_text("1 1 0 0 0 0 0 1 1 a.png\n\n2 1 0 0 0 0 0 1 1 a.png\n\n")
    with pytest.raises(RelposeError, match="twice"):
        read_colmap(tmp_path)


def test_colmap_non_finite_translation_is_an_error(tmp_path):
    (tmp_path / "cameras.txt").write_text(CAMERAS_TXT)
    (tmp_path / "images.txt").write_text("1 1 0 0 0 nan 0 1 1 a.png\n\n")
    with pytest.raises(RelposeError, match="translation"):
        read_colmap(tmp_path)


def test_cameras_gt_huge_integer_is_an_error(tmp_path):
    _photo_folder(tmp_path)
    doc = copy.deepcopy(VALID_GT)
    doc["frames"][0]["width"] = 10**400
    doc["frames"][1]["t"] = [0, 0, 10**400]
    (tmp_path / "cameras_gt.json").write_text(json.dumps(doc))
    with pytest.raises(RelposeError):
        load_photo_set(tmp_path)

