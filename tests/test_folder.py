"""Photo folders: layouts, boxes, masks, ground truth and the errors users will hit."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from relpose_cli.data.folder import crop_boxes, load_crops, load_photo_set
from relpose_cli.errors import RelposeError

SHARED = Path(__file__).resolve().parents[2] / "shared" / "photos"


def _img(path: Path, w: int = 60, h: int = 40, seed: int = 0, exif: int | None = None) -> None:
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    kw = {}
    if exif is not None:
        e = Image.Exif()
        e[0x0112] = exif
        kw["exif"] = e
    Image.fromarray(a).save(path, **kw)


def _set(tmp_path: Path, n: int = 3, sub: bool = False) -> Path:
    d = tmp_path / "set"
    (d / "images" if sub else d).mkdir(parents=True)
    for k in range(n):
        _img((d / "images" if sub else d) / f"im{k}.{'png' if k % 2 else 'jpg'}", seed=k)
    return d


def test_flat_folder_sorted_and_non_images_ignored(tmp_path):
    d = _set(tmp_path, 3)
    (d / "notes.txt").write_text("hello")
    (d / ".hidden.jpg").write_text("x")
    ps = load_photo_set(d)
    assert ps.names == ["im0.jpg", "im1.png", "im2.jpg"]
    assert ps.boxes is None and ps.gt is None and ps.sizes == [(60, 40)] * 3
    crops = load_crops(ps, 16)
    assert len(crops) == 3 and crops[0].image.shape == (16, 16, 3)
    assert crops[0].box == (0.0, -10.0, 60.0, 50.0) and crops[0].width == 60


def test_images_subfolder_with_bbox_list_and_dict(tmp_path):
    d = _set(tmp_path, 3, sub=True)
    (d / "bboxes.json").write_text(json.dumps([[0, 0, 10, 10], [5, 5, 20, 30], [1, 2, 3, 4]]))
    ps = load_photo_set(d)
    assert ps.boxes[1] == (5.0, 5.0, 20.0, 30.0)
    other = tmp_path / "b.json"
    other.write_text(json.dumps({"im0.jpg": [0, 0, 10, 10], "im1": [5, 5, 20, 30],
                                 "im2.jpg": [1, 2, 3, 4], "zzz.jpg": [0, 0, 1, 1]}))
    ps2 = load_photo_set(d, bboxes=other)
    assert ps2.boxes == ps.boxes
    crops = load_crops(ps2, 8)
    assert crops[1].box == pytest.approx((-1.875, 3.125, 26.875, 31.875))


def test_mask_folder_boxes(tmp_path):
    d = _set(tmp_path, 2, sub=True)
    (d / "masks").mkdir()
    for k in range(2):
        m = np.zeros((40, 60), np.uint8)
        m[10:20, 5 + k:30] = 255
        m[0, 0] = 90  # below 0.4 of full scale: ignored
        Image.fromarray(m).save(d / "masks" / f"im{k}.png")
    ps = load_photo_set(d)
    assert ps.boxes == [(5.0, 10.0, 30.0, 20.0), (6.0, 10.0, 30.0, 20.0)]


def test_exif_rotated_photo_with_stored_frame_mask_and_box(tmp_path):
    d = tmp_path / "s"
    (d / "images").mkdir(parents=True)
    (d / "masks").mkdir()
    _img(d / "images" / "a.jpg", 60, 40)
    _img(d / "images" / "b.jpg", 60, 40, seed=1, exif=6)  # shown as 40 x 60
    for n in ("a", "b"):
        m = np.zeros((40, 60), np.uint8)  # drawn on the stored pixels
        m[5:15, 10:30] = 255
        Image.fromarray(m).save(d / "masks" / f"{n}.png")
    ps = load_photo_set(d)
    assert ps.sizes == [(60, 40), (40, 60)] and ps.orientations == [1, 6]
    assert ps.boxes[0] == (10.0, 5.0, 30.0, 15.0)
    assert ps.boxes[1] == (25.0, 10.0, 35.0, 30.0)  # rotated with the photo
    (d / "bboxes.json").write_text(json.dumps([[10, 5, 30, 15], [10, 5, 30, 15]]))
    assert load_photo_set(d).boxes == ps.boxes
    # the crops' square boxes, computed without reading the photos, are those the crops use
    assert crop_boxes(ps) == [c.box for c in load_crops(ps, 16)]


def test_ground_truth(tmp_path):
    d = _set(tmp_path, 2, sub=True)
    frames = [{"file": f"images/im{k}.{'png' if k else 'jpg'}", "width": 60, "height": 40,
               "K": [[50, 0, 30], [0, 50, 20], [0, 0, 1]], "R": np.eye(3).tolist(),
               "t": [0, 0, k + 1]} for k in range(2)]
    (d / "cameras_gt.json").write_text(json.dumps({"convention": "opencv world-to-camera",
                                                   "frames": frames}))
    ps = load_photo_set(d)
    assert set(ps.gt) == {"im0.jpg", "im1.png"}
    assert np.allclose(ps.gt["im1.png"].t, [0, 0, 2]) and ps.gt["im0.jpg"].K[0, 0] == 50
    frames[0]["R"] = [[1, 0], [0, 1]]
    (d / "cameras_gt.json").write_text(json.dumps({"convention": "opencv", "frames": frames}))
    with pytest.raises(RelposeError, match=r"frames\[0\]\.R"):
        load_photo_set(d)


def test_folder_errors(tmp_path):
    with pytest.raises(RelposeError, match="not found"):
        load_photo_set(tmp_path / "nope")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.md").write_text("x")
    with pytest.raises(RelposeError, match="no images"):
        load_photo_set(empty)
    one = tmp_path / "one"
    one.mkdir()
    _img(one / "a.jpg")
    with pytest.raises(RelposeError, match="at least 2"):
        load_photo_set(one)
    with pytest.raises(RelposeError, match="not a folder"):
        load_photo_set(one / "a.jpg")
    dup = _set(tmp_path, 2)
    (dup / "copy.jpg").write_bytes((dup / "im0.jpg").read_bytes())
    with pytest.raises(RelposeError, match="twice"):
        load_photo_set(dup)
    bad = tmp_path / "bad"
    bad.mkdir()
    _img(bad / "a.jpg")
    (bad / "b.jpg").write_text("not an image")
    with pytest.raises(RelposeError, match="b.jpg"):
        load_photo_set(bad)


@pytest.mark.parametrize(
    "content, match",
    [
        ("[[0, 0, 10, 10]]", "lists 1 boxes"),
        ('{"im0.jpg": [0, 0, 10, 10]}', "no box for im1.png"),
        ("{oops", "not valid JSON"),
        ('"a string"', "must be a JSON object"),
        ("[[0, 0, 10, 10], [0, 0, 10], [0, 0, 5, 5]]", "4 finite numbers"),
        ("[[0, 0, 10, 10], [30, 0, 10, 10], [0, 0, 5, 5]]", "empty or inverted"),
        ("[[0, 0, 10, 10], [500, 500, 600, 600], [0, 0, 5, 5]]", "outside"),
    ],
)
def test_bbox_errors(tmp_path, content, match):
    d = _set(tmp_path, 3)
    (d / "bboxes.json").write_text(content)
    with pytest.raises(RelposeError, match=match):
        load_photo_set(d)


def test_mask_errors(tmp_path):
    d = _set(tmp_path, 2, sub=True)
    (d / "masks").mkdir()
    Image.fromarray(np.full((40, 60), 255, np.uint8)).save(d / "masks" / "im0.png")
    with pytest.raises(RelposeError, match="no mask for im1.png"):
        load_photo_set(d)
    Image.fromarray(np.zeros((40, 60), np.uint8)).save(d / "masks" / "im1.png")
    with pytest.raises(RelposeError, match="empty"):
        load_photo_set(d)
    Image.fromarray(np.full((10, 10), 255, np.uint8)).save(d / "masks" / "im0.png")
    with pytest.raises(RelposeError, match="10x10"):
        load_photo_set(d)


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared photos not available")
@pytest.mark.parametrize("name", ["robot", "espresso", "human-toy"])
def test_shared_raydiffusion_examples_boxes_match_masks(name):
    d = SHARED / "raydiffusion_examples" / name
    with_boxes = load_photo_set(d)  # bboxes.json
    with_masks = load_photo_set(d, masks=d / "masks")
    assert len(with_boxes) >= 4 and with_boxes.boxes is not None
    assert np.allclose(with_boxes.boxes, with_masks.boxes)


@pytest.mark.skipif(not SHARED.is_dir(), reason="shared photos not available")
def test_shared_co3d_layout_uses_masks():
    d = next((SHARED / "co3d_subset" / "hydrant").iterdir())
    ps = load_photo_set(d)
    assert len(ps) == 10 and ps.boxes is not None and ps.names[0] == "frame000001.jpg"
