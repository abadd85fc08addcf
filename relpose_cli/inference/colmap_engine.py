"""pycolmap as the geometric engine: the photos' own reconstruction, where it registers them.

One shared camera (SIMPLE_RADIAL, so COLMAP refines a single focal length for the set: photos
of one capture share their lens), SIFT inside the object boxes or masks when given (in a
turntable capture the background moves against the object, and its features would give the
room's rotation), exhaustive matching (N ≤ 20), then a mapper. The largest reconstruction's
cameras are returned by image index; images it leaves out, or every image when mapping fails,
are simply absent. Nothing here imports pycolmap until it is called, and a missing pycolmap or a
failed reconstruction is one warning line and an empty result, never an error.

Which mapper (`incremental_mapping` or the global `global_mapping`) is measured in
`bench/colmap_paths.py`; see RESULTS.md.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from relpose_cli.log import logger

MAPPERS = ("global", "incremental")
MAX_IMAGE_SIZE = 1600  # SIFT on at most this many pixels on the long side


@dataclass
class Reconstruction:
    """R_cam_from_world (3, 3) of each registered image index, and the refined shared focal in
    pixels of the displayed photos (None when nothing was registered, or the photos differ in
    size and so got one camera each)."""

    rotations: dict[int, np.ndarray] = field(default_factory=dict)
    focal: float | None = None
    mapper: str = "global"


def run_mapper(pycolmap, database: Path, images: Path, out: Path, mapper: str,
               seed: int) -> dict:
    """pycolmap's global or incremental mapper on a matched database -> its reconstructions."""
    if mapper == "global":
        opts = pycolmap.GlobalPipelineOptions()
        opts.random_seed = seed
        return pycolmap.global_mapping(database, images, out, options=opts)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = seed
    return pycolmap.incremental_mapping(database, images, out, options=opts)


def _write_masks(folder: Path, names: Sequence[str], sizes: Sequence[tuple[int, int]],
                 boxes: Sequence | None) -> bool:
    """COLMAP mask files (white = keep features) from object boxes; False when there are none."""
    if boxes is None or all(b is None for b in boxes):
        return False
    for name, (w, h), box in zip(names, sizes, boxes, strict=True):
        mask = np.zeros((h, w), np.uint8)
        if box is None:
            mask[:] = 255
        else:
            x1, y1, x2, y2 = (int(round(float(v))) for v in box)
            mask[max(y1, 0):max(y2, 0), max(x1, 0):max(x2, 0)] = 255
        Image.fromarray(mask).save(folder / f"{name}.png")
    return True


def reconstruct(
    paths: Sequence[Path],
    sizes: Sequence[tuple[int, int]],
    boxes: Sequence | None = None,
    orientations: Sequence[int] | None = None,
    mapper: str = "global",
    seed: int = 0,
) -> Reconstruction:
    """Reconstruct the photos `paths` (displayed sizes `sizes`, optional object boxes in
    displayed pixels). Photos with an EXIF rotation are handed to COLMAP as displayed, so its
    cameras are those of the pictures a person sees."""
    if mapper not in MAPPERS:
        raise ValueError(f"unknown mapper {mapper!r}")
    try:
        import pycolmap
    except ImportError:
        logger.warning("pycolmap is not installed: solving from the learned energies only")
        return Reconstruction(mapper=mapper)
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3  # COLMAP logs every step: keep its lines off the terminal
    try:
        return _reconstruct(pycolmap, paths, sizes, boxes, orientations, mapper, seed)
    finally:
        pycolmap.logging.minloglevel = level


def _reconstruct(pycolmap, paths, sizes, boxes, orientations, mapper: str,
                 seed: int) -> Reconstruction:
    pycolmap.set_random_seed(seed)  # RANSAC and the mappers draw from COLMAP's own generator
    names = [f"{k:03d}{Path(p).suffix.lower()}" for k, p in enumerate(paths)]
    with tempfile.TemporaryDirectory(prefix="relpose-colmap-") as tmp:
        tmp_path = Path(tmp)
        images, masks, out = tmp_path / "images", tmp_path / "masks", tmp_path / "sparse"
        for d in (images, masks, out):
            d.mkdir()
        for k, (name, p) in enumerate(zip(names, paths, strict=True)):
            if orientations is not None and orientations[k] != 1:
                from relpose_cli.data.images import read_image

                names[k] = name = f"{k:03d}.png"
                Image.fromarray(read_image(p)).save(images / name)
            else:
                (images / name).symlink_to(Path(p).resolve())
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_RADIAL"
        if _write_masks(masks, names, sizes, boxes):
            reader.mask_path = str(masks)
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = MAX_IMAGE_SIZE
        db = tmp_path / "database.db"
        try:
            shared = len(set(map(tuple, sizes))) == 1  # one camera needs one image size
            mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE
            pycolmap.extract_features(db, images, image_names=names, camera_mode=mode,
                                      reader_options=reader, extraction_options=extraction,
                                      device=pycolmap.Device.cpu)
            pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
            maps = run_mapper(pycolmap, db, images, out, mapper, seed)
        except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError / ValueError
            logger.warning("COLMAP reconstruction failed (%s): learned energies only", e)
            return Reconstruction(mapper=mapper)
    index = {n: k for k, n in enumerate(names)}
    best = Reconstruction(mapper=mapper)
    for rec in maps.values():
        posed = {index[im.name]: np.asarray(im.cam_from_world().rotation.matrix(), np.float64)
                 for im in rec.images.values() if im.has_pose and im.name in index}
        if len(posed) > len(best.rotations):
            focals = [float(c.params[0]) for c in rec.cameras.values()]
            best = Reconstruction(posed, focals[0] if len(focals) == 1 else None, mapper)
    logger.info("COLMAP (%s mapper) registered %d of %d images", mapper, len(best.rotations),
                len(paths))
    return best
