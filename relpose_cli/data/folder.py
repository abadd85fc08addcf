"""A folder of photos of one object (+ optional boxes, masks, ground-truth cameras).

Layouts understood (see `load_photo_set`):
    DIR/*.jpg|*.png|*.heic|*.webp|*.tif|*.avif images directly in the folder (`image_suffixes`), or
    DIR/images/*.jpg ...                       the CO3D / RelPose++ / RayDiffusion layout;
    DIR/bboxes.json                            optional boxes (mapping or sorted list),
    DIR/masks/<stem>.png                       optional masks (box = pixels > 0.4 full scale),
    DIR/cameras_gt.json                        optional ground truth (DESIGN.md format).

Boxes and masks are in the coordinates of the displayed (EXIF-rotated) photo, with one
exception that matches the tools that ship such files (they ignore EXIF): when a photo carries an
EXIF rotation, a mask whose size equals the *stored* size is rotated with the photo, and boxes
are taken as stored-pixel boxes (and rotated) unless they only fit the displayed photo.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from relpose_cli.data.autobox import auto_boxes
from relpose_cli.data.autobox import check_mode as check_box_mode
from relpose_cli.data.images import (
    CROP_OVERSAMPLE,
    CROP_SCALE,
    LARGE_SIDE,
    Box,
    Crop,
    camera_model,
    check_box,
    cut_square,
    image_info,
    image_suffixes,
    make_crop,
    mask_box,
    orient_box,
    read_image,
    read_mask,
    read_reduced,
    square_box,
    whole_image_box,
)
from relpose_cli.errors import RelposeError
from relpose_cli.log import logger

BBOX_FILE = "bboxes.json"
MASK_DIR = "masks"
GT_FILE = "cameras_gt.json"


@dataclass
class GtCamera:
    """Ground-truth camera, OpenCV world-to-camera: x_cam = R @ X + t. K (3, 3) in pixels."""

    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    width: int
    height: int


@dataclass
class PhotoSet:
    """The photos of one object. boxes[i]: object box in displayed pixels, or None (whole image).

    sizes[i] = (width, height) of the displayed photo; orientations[i] = its EXIF orientation;
    box_sources[i] = where boxes[i] came from: "bboxes", "masks", "auto" or "whole";
    mask_paths[i] = the object mask file of photo i when its box came from a mask (else None;
    empty when no masks were read), kept so feature matching can stay on the object itself;
    camera_models[i] = the EXIF "Make Model" of photo i ("" without one).
    """

    root: Path
    paths: list[Path]
    names: list[str]
    boxes: list[Box] | None = None
    gt: dict[str, GtCamera] | None = None
    sizes: list[tuple[int, int]] = field(default_factory=list)
    orientations: list[int] = field(default_factory=list)
    box_sources: list[str] = field(default_factory=list)
    mask_paths: list[Path | None] = field(default_factory=list)
    camera_models: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.paths)


def _image_folder(path: Path) -> Path:
    if not path.exists():
        raise RelposeError(f"photo folder not found: {path}")
    if not path.is_dir():
        from relpose_cli.data.video import is_video

        if is_video(path):
            raise RelposeError(f"{path} is a video: take its frames first (`relpose solve "
                               f"{path.name} --frames N`, or `data.video.extract_frames`)")
        raise RelposeError(f"{path} is not a folder (give the folder that holds the photos)")
    sub = path / "images"
    return sub if sub.is_dir() else path


def _list_images(folder: Path) -> list[Path]:
    images, skipped = [], []
    suffixes = image_suffixes()
    for p in sorted(folder.iterdir(), key=lambda q: q.name):
        if p.name.startswith(".") or not p.is_file():
            continue
        (images if p.suffix.lower() in suffixes else skipped).append(p)
    if skipped:
        logger.info("ignoring %d non-image file(s) in %s: %s", len(skipped), folder,
                    ", ".join(p.name for p in skipped[:5]) + (" ..." if len(skipped) > 5 else ""))
    return images


def _check_duplicates(paths: list[Path]) -> None:
    sizes = [p.stat().st_size for p in paths]  # only files of one size can hold the same image
    seen: dict[str, str] = {}
    for p in (p for p, n in zip(paths, sizes, strict=True) if sizes.count(n) > 1):
        import hashlib  # here: only where two files share a size (4 ms to import)

        digest = hashlib.sha1(p.read_bytes()).hexdigest()
        if digest in seen:
            raise RelposeError(f"the same image appears twice: {seen[digest]} and {p.name}")
        seen[digest] = p.name


def _load_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RelposeError(f"{what} not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RelposeError(f"{what} {path} is not valid JSON: {e}") from None


def _raw_size(w: int, h: int, orient: int) -> tuple[int, int]:
    return (h, w) if orient in (5, 6, 7, 8) else (w, h)


def _fits(box: Box, w: int, h: int) -> bool:
    tol = 0.01 * max(w, h) + 1.0
    return box[0] >= -tol and box[1] >= -tol and box[2] <= w + tol and box[3] <= h + tol


def _orient_given_box(box: Any, name: str, w: int, h: int, orient: int) -> Box:
    """Interpret a user box (stored-pixel frame when the photo has an EXIF rotation)."""
    b = check_box(box, 10**9, 10**9, name)  # validates numbers / order only
    if orient != 1:
        rw, rh = _raw_size(w, h, orient)
        if _fits(b, rw, rh):
            b = orient_box(b, orient, rw, rh)
        else:
            logger.info("box of %s fits only the EXIF-rotated photo; using it as is", name)
    return check_box(b, w, h, name)


def _read_bboxes(path: Path, names: list[str]) -> list[Any]:
    data = _load_json(path, "bounding-box file")
    if isinstance(data, list):
        if len(data) != len(names):
            raise RelposeError(
                f"{path.name} lists {len(data)} boxes but the folder has {len(names)} images "
                "(a list must give one box per image in sorted file-name order)"
            )
        return data
    if isinstance(data, dict):
        by_key = {str(k): v for k, v in data.items()}
        out, missing = [], []
        for n in names:
            key = n if n in by_key else Path(n).stem if Path(n).stem in by_key else None
            if key is None:
                missing.append(n)
            else:
                out.append(by_key.pop(key))
        if missing:
            raise RelposeError(
                f"{path.name} has no box for {', '.join(missing[:3])}"
                + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
            )
        if by_key:
            logger.warning("%s: ignoring boxes for unknown images: %s", path.name,
                           ", ".join(list(by_key)[:5]))
        return out
    raise RelposeError(f"{path.name} must be a JSON object {{name: [x1, y1, x2, y2]}} or a list")


def _mask_files(folder: Path, names: list[str]) -> list[Path]:
    """The <stem>.png mask of every image in `folder` (RelposeError when one is missing)."""
    if not folder.is_dir():
        raise RelposeError(f"mask folder not found: {folder}")
    stems = [Path(n).stem for n in names]
    if len(set(stems)) != len(stems):
        raise RelposeError("two images share a file stem, so their masks cannot be told apart")
    files = []
    for name, stem in zip(names, stems, strict=True):
        cands = [p for p in folder.glob(stem + ".*") if p.suffix.lower() == ".png"]
        if not cands:
            raise RelposeError(f"no mask for {name} in {folder} (expected {stem}.png)")
        files.append(cands[0])
    return files


def _mask_frame(mask_size: tuple[int, int], size: tuple[int, int], orient: int,
                what: str, name: str) -> str:
    """How a (mw, mh) mask maps onto a displayed (w, h) photo: "displayed" (as is), "stored"
    (drawn on the stored pixels of an EXIF-rotated photo) or "scaled" (same aspect ratio)."""
    (mw, mh), (w, h) = mask_size, size
    if (mw, mh) == (w, h):
        return "displayed"
    if orient != 1 and (mw, mh) == _raw_size(w, h, orient):
        return "stored"
    if abs(mw / mh - w / h) < 0.01:
        return "scaled"
    raise RelposeError(f"mask {what} is {mw}x{mh} but {name} is {w}x{h}")


def _mask_boxes(files: list[Path], names: list[str], sizes, orients) -> list[Box]:
    """The object box of each mask file in its photo's displayed pixels."""
    boxes = []
    for name, mpath, (w, h), orient in zip(names, files, sizes, orients, strict=True):
        mask = read_mask(mpath)
        mh, mw = mask.shape
        box = mask_box(mask)
        if box is None:
            raise RelposeError(f"mask {mpath} is empty (no pixel above 0.4 of full scale)")
        frame = _mask_frame((mw, mh), (w, h), orient, mpath.name, name)
        if frame == "stored":
            rw, rh = _raw_size(w, h, orient)
            box = orient_box(box, orient, rw, rh)  # mask drawn on the stored pixels
        elif frame == "scaled":
            s = w / mw
            box = (box[0] * s, box[1] * s, box[2] * s, box[3] * s)  # a scaled mask
        boxes.append(check_box(box, w, h, name))
    return boxes


# Pillow's transpose for each EXIF orientation, as `ImageOps.exif_transpose` applies it.
_EXIF_TRANSPOSE = {
    2: Image.Transpose.FLIP_LEFT_RIGHT, 3: Image.Transpose.ROTATE_180,
    4: Image.Transpose.FLIP_TOP_BOTTOM, 5: Image.Transpose.TRANSPOSE,
    6: Image.Transpose.ROTATE_270, 7: Image.Transpose.TRANSVERSE, 8: Image.Transpose.ROTATE_90,
}


def displayed_mask(mask: str | Path | np.ndarray, size: tuple[int, int], orientation: int = 1,
                   name: str = "image") -> np.ndarray:
    """An object mask (a PNG path, or an (h, w) array: bool, uint8 0-255 or float in [0, 1]) as
    a (H, W) float32 array in [0, 1] over the displayed (W, H) = `size` photo.

    It is read the way `load_photo_set` reads mask boxes: as is when it has the displayed size,
    rotated with the photo when it has the stored size of an EXIF-rotated photo, resized
    (bilinear) when it only shares the aspect ratio. Raises RelposeError for any other size or
    an unreadable file.
    """
    if isinstance(mask, str | Path):
        what, a = Path(mask).name, read_mask(mask).astype(np.float32)
    else:
        raw = np.asarray(mask)
        what, a = "array", raw.astype(np.float32) / (255.0 if raw.dtype == np.uint8 else 1.0)
    if a.ndim != 2 or min(a.shape) < 1:
        raise RelposeError(f"mask {what} for {name} must be one (H, W) channel, got {a.shape}")
    w, h = size
    frame = _mask_frame((a.shape[1], a.shape[0]), (w, h), orientation, what, name)
    if frame == "displayed":
        return a
    im = Image.fromarray(np.ascontiguousarray(a, dtype=np.float32))  # mode "F"
    if frame == "stored":
        return np.asarray(im.transpose(_EXIF_TRANSPOSE[orientation]), dtype=np.float32)
    return np.asarray(im.resize((w, h), Image.Resampling.BILINEAR), dtype=np.float32)


def _as_matrix(value: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise RelposeError(f"{what} must be numbers with shape {shape}") from None
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise RelposeError(f"{what} must be finite numbers with shape {shape}, got {a.shape}")
    return a


def read_gt(path: Path, names: list[str]) -> dict[str, GtCamera]:
    """Parse cameras_gt.json (frames keyed by file name) for the given image names."""
    data = _load_json(path, "ground-truth file")
    frames = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(frames, list):
        raise RelposeError(f"{path.name}: expected an object with a 'frames' list")
    conv = str(data.get("convention", "opencv"))
    if "opencv" not in conv.lower():
        raise RelposeError(f"{path.name}: unsupported convention {conv!r} (need opencv)")
    gt: dict[str, GtCamera] = {}
    for k, fr in enumerate(frames):
        where = f"{path.name} frames[{k}]"
        if not isinstance(fr, dict) or not isinstance(fr.get("file"), str):
            raise RelposeError(f"{where}: missing 'file'")
        name = Path(fr["file"]).name
        size = [fr.get("width"), fr.get("height")]
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and 0 < v < 10**6
                   and float(v).is_integer() for v in size):
            raise RelposeError(f"{where}: 'width' and 'height' must be positive integers")
        width, height = int(size[0]), int(size[1])
        R = _as_matrix(fr.get("R"), (3, 3), f"{where}.R")
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
            raise RelposeError(f"{where}.R is not a rotation matrix")
        gt[name] = GtCamera(R=R, t=_as_matrix(fr.get("t"), (3,), f"{where}.t"),
                            K=_as_matrix(fr.get("K"), (3, 3), f"{where}.K"),
                            width=width, height=height)
    missing = [n for n in names if n not in gt]
    if missing:
        logger.warning("%s has no camera for %d image(s): %s", path.name, len(missing),
                       ", ".join(missing[:5]))
    return {n: gt[n] for n in names if n in gt}


def load_photo_set(
    path: str | Path,
    bboxes: str | Path | None = None,
    masks: str | Path | None = None,
    min_images: int = 2,
    auto: bool = True,
    box: str = "whole",
) -> PhotoSet:
    """Find the photos in `path` (or `path/images/`), sorted by file name, with their boxes.

    bboxes: a bboxes.json (mapping name -> [x1, y1, x2, y2], or a list in sorted-name order);
    masks: a folder of <stem>.png masks. With neither and `auto`, DIR/bboxes.json, then DIR/masks/,
    is used when present. GT cameras come from DIR/cameras_gt.json when present.
    box: what to do when there are still no boxes: "whole" (the whole image) or "auto" (an
    estimated box per photo, `relpose_cli.data.autobox`; the whole image where it is implausible).
    Raises RelposeError for a missing/empty folder, too few or duplicate images, bad boxes.
    """
    root = Path(path)
    folder = _image_folder(root)
    paths = _list_images(folder)
    if not paths:
        kinds = ", ".join(sorted({s.lstrip(".").upper() for s in image_suffixes()}))
        raise RelposeError(f"no images ({kinds}) in {folder}")
    if len(paths) < min_images:
        raise RelposeError(f"need at least {min_images} images, found {len(paths)} in {folder}")
    lower = [p.name.lower() for p in paths]
    if len(set(lower)) != len(lower):
        raise RelposeError(f"{folder} has file names that differ only in case")
    _check_duplicates(paths)
    names = [p.name for p in paths]
    infos = [image_info(p) for p in paths]
    sizes, orients = [(w, h) for w, h, _ in infos], [o for _, _, o in infos]

    if auto and bboxes is None and masks is None:
        if (root / BBOX_FILE).is_file():
            bboxes = root / BBOX_FILE
        elif (root / MASK_DIR).is_dir():
            masks = root / MASK_DIR
    box = check_box_mode(box)
    boxes: list[Box | None] | None = None
    mask_paths: list[Path | None] = []
    sources = ["whole"] * len(paths)
    if bboxes is not None:
        bpath = Path(bboxes)
        raw = _read_bboxes(bpath, names)
        boxes = [_orient_given_box(b, n, w, h, o)
                 for b, n, (w, h), o in zip(raw, names, sizes, orients, strict=True)]
        logger.info("boxes from %s", bpath)
        sources = ["bboxes"] * len(paths)
    elif masks is not None:
        mask_paths = _mask_files(Path(masks), names)
        boxes = _mask_boxes(mask_paths, names, sizes, orients)
        logger.info("boxes from masks in %s", masks)
        sources = ["masks"] * len(paths)

    gt_path = root / GT_FILE
    gt = read_gt(gt_path, names) if gt_path.is_file() else None
    photo_set = PhotoSet(root=root, paths=paths, names=names, boxes=boxes, gt=gt, sizes=sizes,
                         orientations=orients, box_sources=sources, mask_paths=mask_paths,
                         camera_models=[camera_model(p) for p in paths])
    return add_auto_boxes(photo_set) if box == "auto" and boxes is None else photo_set


def add_auto_boxes(photo_set: PhotoSet) -> PhotoSet:
    """Give a photo set without boxes the automatic ones (`autobox.auto_boxes`), in place."""
    boxes, sources = auto_boxes(photo_set.paths)
    photo_set.boxes = [None if b is None else check_box(b, w, h, n)
                       for b, (w, h), n in zip(boxes, photo_set.sizes, photo_set.names,
                                               strict=True)]
    photo_set.box_sources = sources
    logger.info("automatic boxes for %d of %d photos", sources.count("auto"), len(photo_set))
    return photo_set


def load_crops(photo_set: PhotoSet, size: int, scale: float = CROP_SCALE) -> list[Crop]:
    """Read every photo and cut its (size, size, 3) network crop (whole image without a box).

    A JPEG whose long side exceeds LARGE_SIDE is decoded at reduced scale (draft mode), keeping
    at least CROP_OVERSAMPLE x `size` pixels across its crop's square; others in full."""
    crops = []
    for k, (p, n) in enumerate(zip(photo_set.paths, photo_set.names, strict=True)):
        box = photo_set.boxes[k] if photo_set.boxes is not None else None
        w, h = photo_set.sizes[k] if photo_set.sizes else (0, 0)
        if max(w, h) > LARGE_SIDE:
            crops.append(_large_crop(p, n, (w, h), box, size, scale))
            continue
        img = read_image(p)
        crop, sq = make_crop(img, box, size, scale=scale, name=n)
        crops.append(Crop(name=n, image=crop, box=sq, width=img.shape[1], height=img.shape[0]))
    return crops


def _large_crop(path: Path, name: str, size_wh: tuple[int, int], box: Box | None, size: int,
                scale: float) -> Crop:
    """`load_crops` of one large photo: its square in photo pixels, cut from the photo decoded
    at the smallest JPEG scale that keeps CROP_OVERSAMPLE x `size` pixels across it."""
    w, h = size_wh
    sq = whole_image_box(w, h) if box is None else square_box(check_box(box, w, h, name), scale)
    img, (fx, fy) = read_reduced(path, (w, h), CROP_OVERSAMPLE * size / (sq[2] - sq[0]))
    if img.shape[1] == w and img.shape[0] == h:
        crop, sq = make_crop(img, box, size, scale=scale, name=name)
    else:
        crop = cut_square(img, (sq[0] * fx, sq[1] * fy, sq[2] * fx, sq[3] * fy), size)
    return Crop(name=name, image=crop, box=sq, width=w, height=h)


def thumbnail(path: str | Path, max_side: int = 128) -> np.ndarray:
    """A small (h, w, 3) uint8 preview of a photo (for plots)."""
    img = Image.fromarray(read_image(path))
    img.thumbnail((max_side, max_side))
    return np.asarray(img)


def crop_boxes(photo_set: PhotoSet, scale: float = CROP_SCALE) -> list[Box | None] | None:
    """The square box each network crop is cut from (`load_crops`, `images.make_crop`) for
    photos that have an object box, None (the whole photo) for the others; None when no photo
    has one. Computed from the boxes alone, without reading the photos."""
    if photo_set.boxes is None or all(b is None for b in photo_set.boxes):
        return None
    return [None if b is None else square_box(check_box(b, w, h, n), scale)
            for b, (w, h), n in zip(photo_set.boxes, photo_set.sizes, photo_set.names,
                                    strict=True)]


def keypoint_region(photo_set: PhotoSet, still: bool = False
                    ) -> tuple[list[Box | None] | None, list[Path | None] | None]:
    """Where COLMAP looks for keypoints: (boxes, masks) for `colmap_engine.reconstruct`.

    On a walk around the object (the usual capture) the whole photos (None, None): the
    background is part of the same rigid scene, and on the real sets (posed/gold_cape, the CO3D
    frames) it registered as many images as the object boxes or more, one more CO3D draw
    (docs/experiments.md). When the background stands still (`background.still_background`:
    a turntable, where features off the object give the room's rotation) the object only: its
    masks where the set has them (None for photos without one), and each crop's square box.
    still: the object's region whatever the background does."""
    from relpose_cli.data.background import still_background

    boxes = crop_boxes(photo_set)
    if boxes is None or not (still or still_background(photo_set.paths, photo_set.sizes,
                                                       photo_set.boxes)):
        return None, None
    if not still:
        logger.info("the background stands still (a turntable): features on the object only")
    has_masks = photo_set.mask_paths and any(m is not None for m in photo_set.mask_paths)
    return boxes, (list(photo_set.mask_paths) if has_masks else None)


def image_boxes(photo_set: PhotoSet) -> list[tuple[list[float], str]]:
    """Per photo (box [x1, y1, x2, y2] in displayed pixels, source) for cams.json; the whole
    image is [0, 0, W, H]."""
    out = []
    for k, (w, h) in enumerate(photo_set.sizes):
        box = photo_set.boxes[k] if photo_set.boxes is not None else None
        source = photo_set.box_sources[k] if photo_set.box_sources else "whole"
        out.append(([0.0, 0.0, float(w), float(h)] if box is None else [float(v) for v in box],
                     source))
    return out


_INVERSE_ORIENTATION = {1: 1, 2: 2, 3: 3, 4: 4, 5: 5, 6: 8, 7: 7, 8: 6}


def write_bboxes(photo_set: PhotoSet, path: str | Path) -> Path:
    """Write the set's boxes as a bboxes.json mapping {name: [x1, y1, x2, y2]} (atomically), so a
    user can inspect and correct them and `load_photo_set` reads them back.

    Boxes of EXIF-rotated photos are written in stored-pixel coordinates, the frame in which
    `load_photo_set` reads a box that fits the stored photo.
    """
    from relpose_cli.io import write_text_atomic

    doc = {}
    for (box, _), name, (w, h), o in zip(image_boxes(photo_set), photo_set.names,
                                         photo_set.sizes, photo_set.orientations or
                                         [1] * len(photo_set), strict=True):
        if o != 1:
            box = list(orient_box(box, _INVERSE_ORIENTATION[o], w, h))
        doc[name] = [round(float(v), 2) for v in box]
    lines = [f" {json.dumps(name)}: {json.dumps(box)}" for name, box in doc.items()]
    return write_text_atomic(path, "{\n" + ",\n".join(lines) + "\n}\n")
