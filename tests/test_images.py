"""Image reading edge cases, boxes, crops and normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image, ImageOps

from relpose_cli.data.images import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    check_box,
    make_crop,
    mask_box,
    orient_box,
    read_image,
    read_mask,
    square_box,
    to_tensor,
)
from relpose_cli.errors import RelposeError


def _marked(w: int = 40, h: int = 30) -> np.ndarray:
    """An image with a red block in the top-left corner (to see rotations)."""
    a = np.zeros((h, w, 3), np.uint8)
    a[:5, :8] = (255, 0, 0)
    return a


@pytest.mark.parametrize("orientation", [1, 2, 3, 4, 5, 6, 7, 8])
def test_exif_orientation_applied(tmp_path, orientation):
    p = tmp_path / "x.jpg"
    exif = Image.Exif()
    exif[0x0112] = orientation
    Image.fromarray(_marked()).save(p, exif=exif, quality=95)
    img = read_image(p)
    ref = np.asarray(ImageOps.exif_transpose(Image.open(p)).convert("RGB"))
    assert img.shape == ref.shape and img.dtype == np.uint8
    assert np.array_equal(img, ref)
    if orientation in (5, 6, 7, 8):
        assert img.shape[:2] == (40, 30)
    if orientation == 6:  # rotated 90° clockwise: the red block is now top-right
        assert img[2, -3, 0] > 200 and img[-3, 2, 0] < 50


@pytest.mark.parametrize("orientation", [2, 3, 4, 5, 6, 7, 8])
def test_orient_box_matches_exif_transpose(orientation):
    W, H = 50, 30
    raw = np.zeros((H, W), np.uint8)
    raw[4:11, 20:33] = 255  # box (20, 4, 33, 11)
    op = {2: Image.Transpose.FLIP_LEFT_RIGHT, 3: Image.Transpose.ROTATE_180,
          4: Image.Transpose.FLIP_TOP_BOTTOM, 5: Image.Transpose.TRANSPOSE,
          6: Image.Transpose.ROTATE_270, 7: Image.Transpose.TRANSVERSE,
          8: Image.Transpose.ROTATE_90}[orientation]
    shown = np.asarray(Image.fromarray(raw).transpose(op)) / 255.0
    assert orient_box((20, 4, 33, 11), orientation, W, H) == mask_box(shown)


def test_rgba_composited_on_white(tmp_path):
    a = np.zeros((10, 10, 4), np.uint8)
    a[..., 0] = 255
    a[:5, :, 3] = 255  # top half opaque red, bottom transparent
    Image.fromarray(a, "RGBA").save(tmp_path / "a.png")
    img = read_image(tmp_path / "a.png")
    assert img.shape == (10, 10, 3)
    assert tuple(img[0, 0]) == (255, 0, 0) and tuple(img[9, 9]) == (255, 255, 255)


def test_greyscale_16bit_and_palette(tmp_path):
    Image.fromarray(np.full((6, 7), 100, np.uint8), "L").save(tmp_path / "g.png")
    g = read_image(tmp_path / "g.png")
    assert g.shape == (6, 7, 3) and np.all(g == 100)
    a16 = np.full((6, 7), 65535, np.uint16)
    a16[0, 0] = 0
    a16[0, 1] = 32896  # ~ half scale
    Image.fromarray(a16).save(tmp_path / "h.png")
    assert Image.open(tmp_path / "h.png").mode.startswith("I")
    h = read_image(tmp_path / "h.png")
    assert h.dtype == np.uint8 and h[1, 1, 0] == 255 and h[0, 0, 0] == 0
    assert abs(int(h[0, 1, 0]) - 128) <= 1
    Image.fromarray(_marked()).convert("P", palette=Image.Palette.ADAPTIVE).save(tmp_path / "p.png")
    p = read_image(tmp_path / "p.png")
    assert p.shape == (30, 40, 3) and p[0, 0, 0] > 200


def test_not_an_image(tmp_path):
    bad = tmp_path / "bad.jpg"
    bad.write_text("this is not a jpeg")
    with pytest.raises(RelposeError, match="bad.jpg"):
        read_image(bad)
    with pytest.raises(RelposeError, match="not found"):
        read_image(tmp_path / "missing.png")
    trunc = tmp_path / "trunc.jpg"
    Image.fromarray(_marked()).save(tmp_path / "ok.jpg")
    trunc.write_bytes((tmp_path / "ok.jpg").read_bytes()[:100])
    with pytest.raises(RelposeError, match="trunc.jpg"):
        read_image(trunc)


def test_read_mask_modes(tmp_path):
    m = np.zeros((8, 9), np.uint8)
    m[2:5, 3:7] = 255
    Image.fromarray(m).save(tmp_path / "l.png")
    rgba = np.zeros((8, 9, 4), np.uint8)
    rgba[..., 3] = m  # a cut-out: constant colour, alpha varies
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    Image.fromarray(m).convert("RGBA").save(tmp_path / "c.png")  # white on black, opaque
    for name in ("l.png", "a.png", "c.png"):
        assert mask_box(read_mask(tmp_path / name)) == (3, 2, 7, 5), name
    assert mask_box(np.zeros((4, 4))) is None


def test_check_box_errors():
    assert check_box([-1, 0, 50, 30.5], 50, 30) == (0.0, 0.0, 50.0, 30.0)  # clipped
    for bad in ([10, 10, 5, 20], [0, 0, 0, 0], [0, 0, 1], ["a", 0, 1, 1], [0, 0, float("nan"), 5],
                [100, 100, 200, 200], [-50, 0, 10, 10]):
        with pytest.raises(RelposeError):
            check_box(bad, 50, 30, "x.jpg")


def test_square_box_and_crop_geometry():
    assert square_box((10, 20, 30, 60), 1.0) == (0.0, 20.0, 40.0, 60.0)
    img = np.zeros((100, 200, 3), np.uint8)
    img[40:60, 90:110] = 255  # white square centred at (100, 50)
    crop, sq = make_crop(img, (90, 40, 110, 60), 46, scale=1.15)
    assert crop.shape == (46, 46, 3) and crop.dtype == np.uint8
    assert sq == pytest.approx((88.5, 38.5, 111.5, 61.5))
    # the object fills 1/1.15 of the crop, centred
    on = crop[..., 0] > 127
    ys, xs = np.nonzero(on)
    assert abs((xs.min() + xs.max()) / 2 - 22.5) <= 0.6 and abs(xs.max() - xs.min() + 1 - 40) <= 1


def test_crop_pads_black_and_whole_image_default():
    img = np.full((50, 100, 3), 255, np.uint8)
    crop, sq = make_crop(img, None, 20)
    assert sq == (0.0, -25.0, 100.0, 75.0)
    assert np.all(crop[:3] < 10) and np.all(crop[8:12] > 245)  # letter-boxed in black
    crop, sq = make_crop(img, (0, 0, 20, 20), 16)  # box at the corner: outside is black
    assert crop[0, 0, 0] < 10 and crop[15, 15, 0] > 245
    with pytest.raises(RelposeError):
        make_crop(img, (200, 0, 300, 10), 16)


def test_to_tensor_normalisation():
    crops = [np.zeros((4, 4, 3), np.uint8), np.full((4, 4, 3), 255, np.uint8)]
    x = to_tensor(crops)
    assert x.shape == (2, 3, 4, 4) and x.dtype == torch.float32
    mean, std = torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD)
    assert torch.allclose(x[0, :, 0, 0], -mean / std)
    assert torch.allclose(x[1, :, 2, 3], (1 - mean) / std)
    with pytest.raises(RelposeError):
        to_tensor([])
