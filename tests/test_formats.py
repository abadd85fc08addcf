"""Photos as people have them: HEIC, WebP, TIFF, AVIF, 16-bit and RGBA PNG, CMYK JPEG, large
JPEGs; and the copies COLMAP gets of the files it cannot read."""

import json
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image, features

from relpose_cli.data.folder import load_crops, load_photo_set
from relpose_cli.data.images import (
    camera_model,
    exif_focal,
    heif_available,
    image_info,
    image_suffixes,
    read_image,
)
from relpose_cli.inference.colmap_images import (
    camera_groups,
    copy_size,
    stage_images,
)

SAMPLE = Path(__file__).resolve().parents[1] / "sample_images" / "mug"
needs_heif = pytest.mark.skipif(not heif_available(), reason="pillow-heif is not installed")


def _exif(orientation: int = 1, focal35: int | None = None, model: str = "") -> bytes:
    ex = Image.Exif()
    ex[0x0112] = orientation
    if model:
        ex[0x010F], ex[0x0110] = model.split()[0], " ".join(model.split()[1:])
    if focal35 is not None:
        ex.get_ifd(0x8769)[41989] = focal35
    return ex.tobytes()


def _smooth(h: int = 64, w: int = 96) -> np.ndarray:
    """A smooth colour picture (lossy codecs keep it within a few levels), no symmetry."""
    yy, xx = np.mgrid[0:h, 0:w] / max(h, w)
    return np.stack([200 * xx + 30, 180 * yy + 40, 120 + 80 * np.sin(3 * xx + 5 * yy)],
                    -1).clip(0, 255).astype(np.uint8)


@needs_heif
@pytest.mark.parametrize("suffix", [".heic", ".jpg"])
def test_heic_orientation_focal_and_model_are_read_as_from_a_jpeg(tmp_path, suffix):
    stored = _smooth()  # 96 x 64 as stored, to be shown turned 90° clockwise (orientation 6)
    path = tmp_path / f"photo{suffix}"
    Image.fromarray(stored).save(path, exif=_exif(6, 26, "Apple iPhone 15"), quality=95)
    w, h, _ = image_info(path)
    assert (w, h) == (64, 96)  # displayed portrait
    shown = read_image(path)
    assert shown.shape == (96, 64, 3)
    turned = np.rot90(stored, -1)  # what orientation 6 displays
    assert np.abs(shown.astype(int) - turned).mean() < 4
    expected = 26 * math.hypot(64, 96) / math.hypot(36, 24)
    assert exif_focal(path, w, h) == pytest.approx(expected)
    assert camera_model(path) == "Apple iPhone 15"


def _with_chunk_after_idat(png: bytes, kind: bytes, data: bytes) -> bytes:
    """The PNG with one more chunk just before IEND (after the image data)."""
    import struct
    import zlib

    end = png.rindex(b"IEND") - 4
    chunk = struct.pack(">I", len(data)) + kind + data
    return png[:end] + chunk + struct.pack(">I", zlib.crc32(kind + data)) + png[end:]


def test_png_exif_is_read_without_decoding_the_pixels(tmp_path, monkeypatch):
    """Pillow's getexif decodes a whole PNG to find an eXIf chunk after the image data; the
    header is read from the chunks instead (before or after IDAT), once per file version."""
    from PIL import ImageFile

    stored = _smooth()
    before, after = tmp_path / "before.png", tmp_path / "after.png"
    Image.fromarray(stored).save(before, exif=_exif(6, 26, "Apple iPhone 15"))
    Image.fromarray(stored).save(after)
    after.write_bytes(_with_chunk_after_idat(after.read_bytes(), b"eXIf",
                                             _exif(8, 26, "Apple iPhone 15")[6:]))
    decoded = []
    original = ImageFile.ImageFile.load
    monkeypatch.setattr(ImageFile.ImageFile, "load",
                        lambda self: decoded.append(self) or original(self))
    for path, orientation in ((before, 6), (after, 8)):
        assert image_info(path) == (64, 96, orientation)
        focal = 26 * math.hypot(64, 96) / math.hypot(36, 24)
        assert exif_focal(path, 64, 96) == pytest.approx(focal)
        assert camera_model(path) == "Apple iPhone 15"
    assert decoded == []
    assert read_image(after).shape == (96, 64, 3)  # and Pillow itself agrees, decoding it
    Image.fromarray(stored).save(after)  # a new version of the file: read again
    assert image_info(after) == (96, 64, 1)


def test_the_folder_lists_every_readable_kind(tmp_path):
    kinds = [".jpg", ".png", ".webp", ".tif", ".tiff"]
    kinds += [".heic"] if heif_available() else []
    kinds += [".avif"] if features.check("avif") else []
    assert set(kinds) <= set(image_suffixes())
    for k, suffix in enumerate(kinds):
        Image.fromarray(np.roll(_smooth(), 7 * k, axis=1)).save(tmp_path / f"{k}{suffix}")
    (tmp_path / "notes.txt").write_text("not a photo")
    (tmp_path / "clip.gif").write_bytes(b"GIF89a")
    ps = load_photo_set(tmp_path)
    assert [p.suffix for p in ps.paths] == kinds
    assert ps.sizes == [(96, 64)] * len(kinds)
    assert ps.camera_models == [""] * len(kinds)


def _lossless_copies(root: Path) -> dict[str, Path]:
    """The first four mug photos (with their boxes) as decoded pixels in lossless kinds."""
    names = sorted(p.name for p in (SAMPLE / "images").iterdir())[:4]
    boxes = json.loads((SAMPLE / "bboxes.json").read_text())
    out = {}
    for kind in ("png", "webp", "tif", "png16", "rgba"):
        folder = root / kind / "images"
        folder.mkdir(parents=True)
        for name in names:
            rgb = np.asarray(Image.open(SAMPLE / "images" / name).convert("RGB"))
            stem = folder / Path(name).stem
            if kind == "webp":
                Image.fromarray(rgb).save(f"{stem}.webp", lossless=True)
            elif kind == "tif":
                Image.fromarray(rgb).save(f"{stem}.tif")
            elif kind == "png16":  # 48-bit PNG: v * 257 per channel
                cv2.imwrite(f"{stem}.png", rgb[..., ::-1].astype(np.uint16) * 257)
            elif kind == "rgba":
                alpha = np.full(rgb.shape[:2] + (1,), 255, np.uint8)
                Image.fromarray(np.concatenate([rgb, alpha], -1)).save(f"{stem}.png")
            else:
                Image.fromarray(rgb).save(f"{stem}.png")
        (root / kind / "bboxes.json").write_text(json.dumps({Path(n).stem: boxes[n]
                                                             for n in names}))
        out[kind] = root / kind
    return out


def test_lossless_copies_give_the_same_crops(tmp_path):
    folders = _lossless_copies(tmp_path)
    ref = load_photo_set(folders["png"])
    ref_crops = load_crops(ref, 64)
    for kind, folder in folders.items():
        ps = load_photo_set(folder)
        assert ps.box_sources == ["bboxes"] * 4 and ps.boxes == ref.boxes, kind
        crops = load_crops(ps, 64)
        for a, b in zip(crops, ref_crops, strict=True):
            assert np.array_equal(a.image, b.image), kind
            assert a.box == b.box and (a.width, a.height) == (b.width, b.height)
    # and the JPEG originals decode to exactly these pixels
    originals = load_crops(load_photo_set(SAMPLE), 64)[:4]
    for a, b in zip(originals, ref_crops, strict=True):
        assert np.array_equal(a.image, b.image)


def _lossy_copies(folder: Path, kind: str, n: int) -> list[Path]:
    """The first n mug photos saved as HEIC (quality 90) or CMYK JPEG (95) in folder -> the
    originals (the test skips HEIC without pillow-heif)."""
    if kind == "heic" and not heif_available():
        pytest.skip("pillow-heif is not installed")
    folder.mkdir(exist_ok=True)
    src = sorted((SAMPLE / "images").iterdir())[:n]
    for p in src:
        im = Image.open(p).convert("RGB")
        if kind == "heic":
            im.save(folder / f"{p.stem}.heic", quality=90)
        else:
            im.convert("CMYK").save(folder / f"{p.stem}.jpg", quality=95)
    return src


@pytest.mark.parametrize("kind", ["heic", "cmyk"])
def test_lossy_copies_read_close_to_the_originals(tmp_path, kind):
    src = _lossy_copies(tmp_path, kind, 3)
    ps = load_photo_set(tmp_path)
    assert len(ps) == 3 and ps.sizes == [(320, 240)] * 3
    for p, q in zip(ps.paths, src, strict=True):
        diff = np.abs(read_image(p).astype(int) - read_image(q).astype(int))
        assert diff.mean() < 6, (kind, diff.mean())


def test_colmap_gets_copies_of_what_it_cannot_read(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    src = tmp_path / "src"
    src.mkdir()
    pic = Image.fromarray(_smooth())
    files = {"a.jpg": {}, "b.png": {}, "c.tif": {}, "d.webp": {"lossless": True},
             "e.jpg": {"exif": _exif(6)}}
    if heif_available():
        files["f.heic"] = {}
    for name, opts in files.items():
        pic.save(src / name, **opts)
    pic.convert("CMYK").save(src / "g.jpg")
    paths = sorted(src.iterdir())
    sizes = [image_info(p)[:2] for p in paths]
    orients = [image_info(p)[2] for p in paths]
    staged = stage_images(tmp_path / "images", paths, sizes, orients, [0] * len(paths), 1600)
    links = {n for n in staged.names if (tmp_path / "images" / n).is_symlink()}
    assert links == {"000.jpg", "001.png", "002.tif"}  # what COLMAP decodes itself
    for name, size in zip(staged.names, sizes, strict=True):
        bitmap = pycolmap.Bitmap.read(str(tmp_path / "images" / name), as_rgb=False)
        assert bitmap is not None and (bitmap.width, bitmap.height) == size, name
    assert staged.scales == [(1.0, 1.0)] * len(paths)


def test_large_photos_are_handed_over_at_sift_size(tmp_path, monkeypatch):
    from relpose_cli.data import images

    monkeypatch.setattr(images, "LARGE_SIDE", 80)
    Image.fromarray(_smooth(90, 120)).save(tmp_path / "big.jpg", quality=95)
    Image.fromarray(_smooth(60, 80)).save(tmp_path / "small.jpg", quality=95)
    paths = [tmp_path / "big.jpg", tmp_path / "small.jpg"]
    staged = stage_images(tmp_path / "images", paths, [(120, 90), (80, 60)], None, [0, 1], 40)
    assert staged.names == ["000.png", "001.jpg"]
    assert staged.sizes == [(40, 30), (80, 60)] and copy_size((120, 90), 40) == (40, 30)
    assert staged.scales == [(3.0, 3.0), (1.0, 1.0)]
    assert Image.open(tmp_path / "images" / "000.png").size == (40, 30)


def test_one_camera_per_size_and_phone():
    sizes = [(40, 30)] * 3 + [(30, 40), (40, 30)]
    models = ["A x", "A x", "B y", "A x", "A x"]
    assert camera_groups(sizes, models) == [0, 0, 1, 2, 0]
    assert camera_groups(sizes) == [0, 0, 0, 1, 0]


def _database(pycolmap, path):
    """Everything an import writes: cameras, rigs, frames, images."""
    db = pycolmap.Database.open(path)
    try:
        return ([(c.camera_id, c.model, c.width, c.height, list(c.params),
                  c.has_prior_focal_length) for c in db.read_all_cameras()],
                [str(r) for r in db.read_all_rigs()], [str(f) for f in db.read_all_frames()],
                [(i.image_id, i.name, i.camera_id) for i in db.read_all_images()])
    finally:
        db.close()


@pytest.mark.parametrize("params", ["", "300,40,30,0"])
def test_cameras_written_as_colmaps_import_makes_them(tmp_path, params):
    """Without EXIF the cameras and images are written directly (no decode), with EXIF COLMAP
    imports them; either way the database, and the shared cameras' one, are COLMAP's own."""
    pycolmap = pytest.importorskip("pycolmap")
    from relpose_cli.inference.colmap_images import import_in_order, share_cameras

    for exif in (False, True):
        folder = tmp_path / f"exif{exif}"
        folder.mkdir()
        names = []
        for k in range(4):
            ex = Image.Exif()
            ex.get_ifd(0x8769)[0xA405] = 24 + 4 * k  # FocalLengthIn35mmFilm
            Image.fromarray(np.roll(_smooth(60, 80), k, axis=1)).save(
                folder / f"{k:03d}.jpg", **({"exif": ex} if exif else {}))
            names.append(f"{k:03d}.jpg")
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_RADIAL"
        reader.camera_params = params
        for label, mode, groups in (("apart", pycolmap.CameraMode.PER_IMAGE, [0, 1, 2, 3]),
                                    ("one", pycolmap.CameraMode.SINGLE, [0, 0, 0, 0])):
            theirs = tmp_path / f"{exif}-{label}-colmap.db"
            pycolmap.Database.open(theirs).close()
            pycolmap.import_images(theirs, folder, camera_mode=mode, image_names=names,
                                   options=reader)
            apart, ours = tmp_path / f"{exif}-{label}-apart.db", tmp_path / f"{exif}-{label}.db"
            import_in_order(pycolmap, apart, folder, names, [(80, 60)] * 4, reader, exif)
            share_cameras(pycolmap, apart, ours, groups)
            assert _database(pycolmap, ours) == _database(pycolmap, theirs)
        if exif and not params:  # the EXIF focal was read: each photo's own
            focals = [c[4][0] for c in _database(pycolmap, apart)[0]]
            assert len(set(focals)) == 4


def test_groups_of_several_photos_get_a_folder_each(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for k in range(3):
        Image.fromarray(np.roll(_smooth(), k, axis=1)).save(src / f"{k}.png")
    paths = sorted(src.iterdir())
    staged = stage_images(tmp_path / "images", paths, [(96, 64)] * 3, None, [0, 1, 0], 1600)
    assert staged.names == ["cam00/000.png", "cam01/001.png", "cam00/002.png"]
    assert all((tmp_path / "images" / n).is_file() for n in staged.names)
    shutil.rmtree(tmp_path / "images")


def test_large_jpegs_are_cropped_from_a_draft_decode(tmp_path, monkeypatch):
    """Above LARGE_SIDE a JPEG's crop comes from a reduced decode with >= CROP_OVERSAMPLE x
    the network size across its square: the same box, nearly the same pixels."""
    from relpose_cli.data import folder as folder_mod
    from relpose_cli.data import images

    big = cv2.resize(cv2.imread(str(sorted((SAMPLE / "images").iterdir())[0])), (1280, 960),
                     interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(tmp_path / "big.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 95])
    cv2.imwrite(str(tmp_path / "big2.jpg"), big[:, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    (tmp_path / "bboxes.json").write_text(json.dumps({"big.jpg": [300, 250, 900, 800],
                                                      "big2.jpg": [380, 250, 980, 800]}))
    ps = load_photo_set(tmp_path)
    full = load_crops(ps, 32)
    reads = []
    real = images.read_image

    def spy(path, reduce=None):
        out = real(path, reduce)
        reads.append(out.shape)
        return out

    monkeypatch.setattr(folder_mod, "LARGE_SIDE", 1000)
    monkeypatch.setattr(images, "read_image", spy)
    reduced = load_crops(ps, 32)
    assert reads == [(240, 320, 3)] * 2  # 1/4 scale: 690 px square -> 172 px >= 4 x 32
    for a, b in zip(reduced, full, strict=True):
        assert a.box == b.box and (a.width, a.height) == (b.width, b.height) == (1280, 960)
        assert np.abs(a.image.astype(int) - b.image).mean() < 4


def _solve(folder: Path, out: Path) -> dict:
    """`relpose solve folder` learned-only (the copies' geometry is tested apart) -> cams.json."""
    from typer.testing import CliRunner

    from relpose_cli.cli.app import app

    res = CliRunner().invoke(app, ["solve", str(folder), "--out", str(out), "-q",
                                   "--geometry", "off"])
    assert res.exit_code == 0, res.output
    return json.loads(out.read_text())


def _angles(a: dict, b: dict) -> np.ndarray:
    """Degrees between the two solves' rotations of each image (same order)."""
    Ra = np.array([im["R_cam_from_world"] for im in a["images"]])
    Rb = np.array([im["R_cam_from_world"] for im in b["images"]])
    cos = (np.einsum("nij,nij->n", Ra, Rb) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_lossless_copies_solve_to_the_same_cameras(tmp_path):
    folders = _lossless_copies(tmp_path)
    ref = _solve(folders["png"], tmp_path / "png.json")
    for kind, folder in folders.items():
        doc = _solve(folder, tmp_path / f"{kind}.json")
        assert [Path(im["name"]).stem for im in doc["images"]] == [
            Path(im["name"]).stem for im in ref["images"]], kind
        assert _angles(doc, ref).max() < 1.0, kind


@pytest.mark.parametrize("kind", ["heic", "cmyk"])
def test_lossy_copies_solve_every_photo(tmp_path, kind):
    folder = tmp_path / "set"
    _lossy_copies(folder, kind, 4)
    doc = _solve(folder, tmp_path / "cams.json")
    assert len(doc["images"]) == 4
    assert all(np.isfinite(im["R_cam_from_world"]).all() for im in doc["images"])


@needs_heif
def test_a_heic_set_solves_with_its_exif_focal_and_displayed_orientation(tmp_path):
    folder = tmp_path / "set"
    folder.mkdir()
    for p in sorted((SAMPLE / "images").iterdir())[:3]:
        stored = np.rot90(np.asarray(Image.open(p).convert("RGB")), 1)  # the phone's sideways
        Image.fromarray(stored).save(folder / f"{p.stem}.heic", quality=90,
                                     exif=_exif(6, 26, "Apple iPhone 15"))
    doc = _solve(folder, tmp_path / "cams.json")
    assert doc["solver"]["focal_source"] == "exif"
    assert {(im["width"], im["height"]) for im in doc["images"]} == {(320, 240)}  # as displayed
    expected = 26 * math.hypot(320, 240) / math.hypot(36, 24)
    assert doc["images"][0]["focal"] == pytest.approx(expected)

