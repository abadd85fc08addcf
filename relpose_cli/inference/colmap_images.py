"""The photos as COLMAP's image reader gets them, and which of them share a camera.

COLMAP decodes the files itself: JPEG, PNG and TIFF it reads, HEIC / HEIF, WebP and AVIF it
cannot (pycolmap's `Bitmap.read` returns nothing for them), and it ignores the EXIF orientation.
So a photo is linked as it is unless it needs a converted copy (a PNG of the photo as displayed):
a file of another kind, a CMYK JPEG (the grey image COLMAP derives from its four channels is not
the photo's), an EXIF rotation, or a long side above `images.LARGE_SIDE` (copies at the size
COLMAP's SIFT reads, so a 48 MP photo is decoded once, in JPEG draft mode, and not again inside
COLMAP at full size). Coordinates COLMAP reports on a copy are in the copy's pixels; `Staged`
records the factor back to the photo's.

Cameras: one per (displayed size, EXIF "Make Model") group, so two phones, or the same phone at
two sizes, get their own intrinsics while photos of one capture share theirs.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Sequence
from dataclasses import dataclass
from pathlib import Path

from PIL import Image

COLMAP_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
COPY_MODES = ("CMYK", "YCbCr", "LAB")  # decoded differently by COLMAP: handed over as RGB copies


@dataclass
class Staged:
    """names[i]: photo i's file name inside the staged images folder (with its camera group's
    sub-folder when groups share a camera); sizes[i]: the (w, h) COLMAP reads; scales[i]: photo
    pixels per staged pixel (sx, sy), (1, 1) unless the copy was shrunk."""

    names: list[str]
    sizes: list[tuple[int, int]]
    scales: list[tuple[float, float]]


def camera_groups(sizes: Sequence[tuple[int, int]], models: Sequence[str] | None = None
                  ) -> list[int]:
    """Camera index of each photo: one camera per distinct (size, model), numbered in the order
    the photos first show them."""
    keys: dict[Hashable, int] = {}
    out = []
    for k, size in enumerate(sizes):
        key = (tuple(size), models[k] if models is not None else "")
        out.append(keys.setdefault(key, len(keys)))
    return out


def copy_size(size: tuple[int, int], max_side: int) -> tuple[int, int]:
    """(w, h) of a copy whose long side is `max_side` (the size itself when it is not larger)."""
    w, h = size
    if max(w, h) <= max_side:
        return w, h
    s = max_side / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def _needs_copy(path: Path, orientation: int, size: tuple[int, int]) -> bool:
    from relpose_cli.data.images import LARGE_SIDE

    if orientation != 1 or path.suffix.lower() not in COLMAP_SUFFIXES:
        return True
    if max(size) > LARGE_SIDE:
        return True
    try:
        with Image.open(path) as im:
            return im.mode in COPY_MODES
    except Exception:  # noqa: BLE001 - unreadable: let COLMAP say so
        return False


def _write_copy(path: Path, target: Path, size: tuple[int, int], out: tuple[int, int]) -> None:
    """A PNG of the photo as displayed, at `out` (w, h) pixels (JPEGs decoded in draft mode)."""
    from relpose_cli.data.images import read_image

    reduce = max(out[0] / size[0], out[1] / size[1])
    im = Image.fromarray(read_image(path, reduce if reduce < 1 else None))
    if im.size != out:
        im = im.resize(out, Image.Resampling.LANCZOS)
    im.save(target, compress_level=1)


def stage_images(folder: Path, paths: Sequence[Path], sizes: Sequence[tuple[int, int]],
                 orientations: Sequence[int] | None, groups: Sequence[int],
                 max_side: int) -> Staged:
    """Link or copy every photo into `folder` as `NNN.ext` (photo order; `camNN/NNN.ext` when
    groups of several photos each share a camera); copies are PNGs at most `max_side` px on the
    long side where the photo is larger than `images.LARGE_SIDE`."""
    from relpose_cli.data.images import LARGE_SIDE

    sub = len(set(groups)) not in (1, len(groups))
    names, staged, scales = [], [], []
    for k, (p, size) in enumerate(zip(paths, sizes, strict=True)):
        p = Path(p)
        orient = orientations[k] if orientations is not None else 1
        copy = _needs_copy(p, orient, size)
        name = f"{k:03d}{'.png' if copy else p.suffix.lower()}"
        if sub:
            name = f"cam{groups[k]:02d}/{name}"
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        out = copy_size(size, max_side) if max(size) > LARGE_SIDE else tuple(size)
        if copy:
            _write_copy(p, target, size, out)
        else:
            target.symlink_to(p.resolve())
        names.append(name)
        staged.append((int(out[0]), int(out[1])))
        scales.append((size[0] / out[0], size[1] / out[1]))
    return Staged(names, staged, scales)


def scale_focal(focal: float | None, scale: tuple[float, float]) -> float | None:
    """A focal in staged pixels -> photo pixels (the mean of the two axes' factors)."""
    if focal is None or not math.isfinite(focal):
        return focal
    return float(focal) * (scale[0] + scale[1]) / 2


def import_in_order(pycolmap, database: Path, images: Path, names: Sequence[str],
                    sizes: Sequence[tuple[int, int]], reader, exif: bool) -> None:
    """A new `database` with the images `names` (staged (w, h) `sizes`) and a camera each,
    numbered in `names` order (the extractor's threads number images as they finish, and the
    mappers' results depend on the ids). COLMAP's own import decodes every photo for its size
    and EXIF focal: it runs only where a photo has `exif`; without, the cameras it would make
    (`default_camera`) are written directly."""
    if exif:
        pycolmap.Database.open(database).close()
        pycolmap.import_images(database, images, camera_mode=pycolmap.CameraMode.PER_IMAGE,
                               image_names=list(names), options=reader)
        return
    cameras = [default_camera(pycolmap, w, h, reader) for w, h in sizes]
    write_images(pycolmap, database, names, cameras, range(len(names)))


def default_camera(pycolmap, width: int, height: int, reader):
    """The camera COLMAP's import makes with `reader`'s options for a photo without EXIF focal:
    its camera model, focal 1.2 x the long side and no prior (or its `camera_params`, a prior)."""
    camera = pycolmap.Camera.create_from_model_name(
        pycolmap.INVALID_CAMERA_ID, reader.camera_model, 1.2 * max(width, height), width, height)
    camera.has_prior_focal_length = bool(reader.camera_params)
    if reader.camera_params:
        camera.params = [float(v) for v in reader.camera_params.split(",")]
    return camera


def write_images(pycolmap, database: Path, names: Sequence[str], cameras: Sequence,
                 groups: Sequence[int]) -> None:
    """A new `database` as COLMAP's import writes it: for each group the camera of its first
    image (`cameras[i]`: image i's camera), a rig on it, then each image and its frame, in
    `names` order."""
    db = pycolmap.Database.open(database)
    try:
        written: dict[int, tuple] = {}
        for name, camera, group in zip(names, cameras, groups, strict=True):
            if group not in written:
                camera = pycolmap.Camera(camera.todict())
                camera.camera_id = db.write_camera(camera)
                rig = pycolmap.Rig()
                rig.add_ref_sensor(camera.sensor_id)
                written[group] = (camera, db.write_rig(rig))
            camera, rig_id = written[group]
            image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera.camera_id))
            frame = pycolmap.Frame()
            frame.rig_id = rig_id
            frame.add_data_id(pycolmap.data_t(camera.sensor_id, image_id))
            db.write_frame(frame)
    finally:
        db.close()


def share_cameras(pycolmap, database: Path, target: Path, groups: Sequence[int]) -> None:
    """A new `target` with `database`'s images (a camera each), the photos of one group sharing
    the camera of its first photo, as COLMAP's SINGLE / PER_FOLDER import makes it."""
    db = pycolmap.Database.open(database)
    try:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
    finally:
        db.close()
    write_images(pycolmap, target, [im.name for im in images],
                 [cameras[im.camera_id] for im in images], groups)


def copy_matched(pycolmap, database: Path, target: Path) -> None:
    """Copy the matched `database`'s keypoints, matches and two-view geometries into `target`,
    the same images with other cameras (`share_cameras`), so with the same ids and pairs. Not
    the descriptors: the mappers and the focal calibration do not read them (the same cameras
    bit for bit on ten sets without them), and the calibration copies this database up to
    seven times (0.04-0.06 s less at 20 photos)."""
    src, out = pycolmap.Database.open(database), pycolmap.Database.open(target)
    try:
        ids = {im.name: im.image_id for im in out.read_all_images()}
        for im in src.read_all_images():
            if ids[im.name] != im.image_id:
                raise RuntimeError("image ids differ between the two databases")
            out.write_keypoints(im.image_id, src.read_keypoints(im.image_id))
        for pair_id, matches in zip(*src.read_all_matches(), strict=True):
            out.write_matches(*pycolmap.pair_id_to_image_pair(pair_id), matches)
        for pair_id, geometry in zip(*src.read_two_view_geometries(), strict=True):
            out.write_two_view_geometry(*pycolmap.pair_id_to_image_pair(pair_id), geometry)
    finally:
        src.close()
        out.close()
