"""Read photos, find the object, cut the square crop the network sees, normalise.

Conventions
- Images are returned as they are *displayed*: the EXIF orientation tag is applied
  (`ImageOps.exif_transpose`), so a portrait phone photo is portrait here.
- Boxes are `(x1, y1, x2, y2)` in pixel-edge coordinates of the displayed image: the top-left
  pixel covers [0, 1) x [0, 1); `x2`, `y2` are exclusive (a mask's box is `[xmin, ymin, xmax+1,
  ymax+1]`), which is what RelPose++ / RayDiffusion ship in their `bboxes.json`.
- Crop (the paper, Sec. 4): a square of side `max(w, h) * scale` (scale 1.15) centred on the box,
  resized to the network size with Pillow's antialiased BICUBIC filter. Parts of the square outside
  the photo are filled with **black**, like the reference implementation (PIL crop semantics).
- Without a box or mask the **whole image** is used: a square of side `max(W, H)` centred on the
  photo (no extra enlargement), i.e. the photo letter-boxed in black. Automatic boxes for photo
  sets without boxes or masks are estimated in `relpose_cli.data.autobox`.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from relpose_cli.errors import RelposeError

if TYPE_CHECKING:
    from torch import Tensor

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
MASK_THRESHOLD = 0.4  # fraction of full scale above which a mask pixel is foreground
CROP_SCALE = 1.15  # the paper's box enlargement
EXIF_ORIENTATION_TAG = 0x0112

Box = tuple[float, float, float, float]


@dataclass
class Crop:
    """One network input: the square crop and where it came from.

    image: (S, S, 3) uint8 RGB; box: the square (x1, y1, x2, y2) in source pixels (may extend
    past the photo); width, height: size of the displayed source photo.
    """

    name: str
    image: np.ndarray
    box: Box
    width: int
    height: int


# ---------------------------------------------------------------------------------------------
# Reading


# Suffixes of the photos a folder is read for. HEIC / HEIF (the iPhone's default) through the
# pillow-heif plugin, registered the first time such a file is opened; AVIF where the installed
# Pillow decodes it.
BASE_SUFFIXES = (".jpg", ".jpeg", ".png", ".webp", ".tif", ".tiff")
HEIF_SUFFIXES = (".heic", ".heif")
AVIF_SUFFIXES = (".avif",)


@functools.cache
def heif_available() -> bool:
    """Register pillow-heif's HEIC/HEIF opener with Pillow (once); False when it is missing."""
    try:
        import pillow_heif
    except ImportError:
        return False
    pillow_heif.register_heif_opener()
    return True


@functools.cache
def image_suffixes() -> tuple[str, ...]:
    """The photo suffixes this installation reads (lower case, with the dot). Whether the
    plugins are installed is looked up, not imported: they load when such a file is opened."""
    from importlib.util import find_spec

    out = BASE_SUFFIXES
    if find_spec("pillow_heif") is not None:
        out += HEIF_SUFFIXES
    if find_spec("PIL._avif") is not None:  # Pillow's own AVIF decoder, where it was built
        out += AVIF_SUFFIXES
    return out


def _plugins_for(path: str | Path) -> None:
    """Make sure Pillow can open `path`: the HEIF plugin for .heic / .heif files."""
    if Path(path).suffix.lower() in HEIF_SUFFIXES:
        heif_available()


# What Pillow raises for a file that is not a readable image (truncated, corrupt, a bomb).
UNREADABLE = (UnidentifiedImageError, Image.DecompressionBombError, OSError, SyntaxError,
              ValueError)


def unreadable(path: str | Path, error: BaseException) -> RelposeError:
    """The one-line error for a photo its decoder rejects (libheif's messages span lines)."""
    return RelposeError(f"cannot read image {path}: not a readable image "
                        f"({' '.join(str(error).split())})")


def _open(path: str | Path, reduce: float | None = None) -> Image.Image:
    """Open and decode a photo; `reduce` < 1: a JPEG is decoded at the smallest DCT scale
    (1/2, 1/4, 1/8) that keeps at least that fraction of its size (Pillow's draft mode)."""
    path = Path(path)
    if not path.is_file():
        raise RelposeError(f"image not found: {path}")
    _plugins_for(path)
    try:
        im = Image.open(path)
        if reduce is not None and reduce < 1 and im.format == "JPEG":
            w, h = im.size
            im.draft(im.mode, (max(1, math.ceil(w * reduce)), max(1, math.ceil(h * reduce))))
        im.load()
    except UNREADABLE as e:
        raise unreadable(path, e) from None
    return im


def _png_exif(path: str | Path) -> bytes | None:
    """The eXIf chunk of a PNG file, found by walking its chunk headers (no pixel decoding)."""
    with open(path, "rb") as f:
        if f.read(8) != b"\x89PNG\r\n\x1a\n":
            return None
        while len(head := f.read(8)) == 8:
            length, kind = struct.unpack(">I4s", head)
            if kind == b"eXIf":
                return f.read(length)
            if kind == b"IEND":
                return None
            f.seek(length + 4, 1)  # the chunk's data and its CRC
    return None


def _exif_of(im: Image.Image) -> Image.Exif:
    """An opened image's EXIF block without decoding its pixels: Pillow's `getexif` decodes a
    whole PNG to look for an eXIf chunk after the image data (about 20 ms a 540x960 photo, six
    times over per photo in a solve), so a PNG's chunks are walked instead."""
    if im.format == "PNG" and "exif" not in im.info and getattr(im, "filename", ""):
        exif = Image.Exif()
        data = _png_exif(im.filename)
        if data:
            exif.load(data)
        return exif
    return im.getexif()


def _orientation(tags: Mapping[int, object]) -> int:
    """The EXIF orientation tag (1..8; 1 = as stored, also for a malformed value)."""
    try:
        value = int(tags.get(EXIF_ORIENTATION_TAG, 1))  # type: ignore[call-overload]
    except (TypeError, ValueError, OverflowError):
        return 1
    return value if 1 <= value <= 8 else 1


EXIF_FOCAL_35MM_TAG = 41989  # FocalLengthIn35mmFilm, in the Exif IFD
EXIF_MAKE_TAG, EXIF_MODEL_TAG = 0x010F, 0x0110


@dataclass(frozen=True)
class Header:
    """What a photo's header says: its displayed size, EXIF orientation and EXIF tags (the
    first IFD merged with the Exif IFD; empty when it has none or they are malformed)."""

    width: int
    height: int
    orientation: int
    tags: Mapping[int, object]


def photo_header(path: str | Path) -> Header:
    """The `Header` of a photo, read once per file version (a solve asks for each photo's size,
    orientation, focal and camera model at different steps). RelposeError if unreadable."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError:
        raise RelposeError(f"image not found: {path}") from None
    return _header(str(path.resolve()), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4096)
def _header(path: str, mtime_ns: int, size: int) -> Header:
    _plugins_for(path)
    try:
        with Image.open(path) as im:
            w, h = im.size
            first: dict = {}
            try:
                exif = _exif_of(im)
                first = dict(exif)
                tags = {**first, **exif.get_ifd(0x8769)}  # the Exif IFD: FocalLengthIn35mmFilm
            except Exception:  # malformed EXIF: no tags (the orientation if it was read)
                tags = {}
    except UNREADABLE as e:
        raise unreadable(path, e) from None
    orient = _orientation(first)
    if orient in (5, 6, 7, 8):
        w, h = h, w
    return Header(w, h, orient, tags)


def focal_from_exif(exif: Mapping[int, object] | None, width: int, height: int) -> float | None:
    """Focal length in pixels from EXIF `FocalLengthIn35mmFilm`, else None.

    The 35 mm equivalent is defined on the diagonal (43.27 mm for a 36×24 mm frame), which makes
    the conversion independent of the EXIF orientation. `exif` is e.g. `PIL.Image.getexif()`
    merged with its Exif IFD (`getexif().get_ifd(0x8769)`).
    """
    if not exif:
        return None
    try:
        f35 = float(exif.get(EXIF_FOCAL_35MM_TAG))  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        return None
    if not math.isfinite(f35) or f35 <= 0:
        return None
    return f35 * math.hypot(width, height) / math.hypot(36.0, 24.0)


def exif_focal(path: str | Path, width: int, height: int) -> float | None:
    """Focal length in pixels of the displayed width x height photo from its EXIF, else None."""
    try:
        return focal_from_exif(photo_header(path).tags, width, height)
    except RelposeError:  # unreadable: no focal from it
        return None


def camera_model(path: str | Path) -> str:
    """The EXIF "Make Model" of the camera that took a photo ("" when it has none), so photos
    from two phones get a camera each in the geometry."""
    try:
        tags = photo_header(path).tags
    except RelposeError:  # unreadable: no model
        return ""
    parts = [str(tags.get(tag, "")).strip("\x00 ") for tag in (EXIF_MAKE_TAG, EXIF_MODEL_TAG)]
    return " ".join(p for p in parts if p)


def image_info(path: str | Path) -> tuple[int, int, int]:
    """(displayed width, displayed height, EXIF orientation) from the header only (cheap)."""
    head = photo_header(path)
    return head.width, head.height, head.orientation


def _to_rgb8(im: Image.Image) -> np.ndarray:
    """Any Pillow mode -> (H, W, 3) uint8: alpha composited on white, 16-bit scaled to 8-bit."""
    mode = im.mode
    if mode == "P" or mode == "PA":
        im = im.convert("RGBA")
        mode = "RGBA"
    if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I", "F"):
        a = np.asarray(im, dtype=np.float64)
        top = 65535.0 if mode.startswith("I;16") or a.max() > 255 else 255.0
        if mode == "F":
            top = 1.0 if a.max() <= 1.0 else 255.0
        g = np.clip(np.round(a / top * 255.0), 0, 255).astype(np.uint8)
        return np.repeat(g[..., None], 3, axis=2)
    if mode in ("RGBA", "LA", "La", "RGBa"):
        rgba = im.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        im = Image.alpha_composite(white, rgba)
    if im.mode != "RGB":
        im = im.convert("RGB")
    return np.asarray(im, dtype=np.uint8).copy()


def read_image(path: str | Path, reduce: float | None = None) -> np.ndarray:
    """Read a photo (JPEG, PNG, WebP, TIFF, HEIC, AVIF) as displayed (EXIF orientation
    applied) -> (H, W, 3) uint8 RGB.

    RGBA / LA / palette-with-transparency are composited on white; greyscale becomes RGB;
    16-bit images are scaled to 8 bits. Raises RelposeError naming the file if unreadable.
    reduce: see `read_reduced` (the image may then be smaller than the photo).
    """
    im = _open(path, reduce)
    try:
        im = ImageOps.exif_transpose(im)
    except Exception:  # a broken EXIF block: keep the stored orientation
        pass
    return _to_rgb8(im)


# Photos whose long side exceeds LARGE_SIDE (above 12 MP) are decoded at the size each step
# needs: JPEG draft mode for the crops (the crop's square keeps >= CROP_OVERSAMPLE x the network
# size in pixels), copies at SIFT size for COLMAP. Photos up to it are decoded in full, as always.
LARGE_SIDE = 4000
CROP_OVERSAMPLE = 4


def read_reduced(path: str | Path, size: tuple[int, int], reduce: float
                 ) -> tuple[np.ndarray, tuple[float, float]]:
    """`read_image` of a displayed `size` (W, H) photo decoded at reduced scale where it is a
    JPEG (at least `reduce` of its size) -> (image, (fx, fy)): image pixels per photo pixel."""
    img = read_image(path, reduce)
    return img, (img.shape[1] / size[0], img.shape[0] / size[1])


def read_mask(path: str | Path) -> np.ndarray:
    """Read a mask PNG as stored (no EXIF handling) -> (H, W) float in [0, 1].

    Grey / 16-bit: value / full scale. RGB(A): the largest colour channel, unless the colour is
    constant and only alpha varies (a cut-out), then alpha. Palette: index > 0 is foreground.
    """
    im = _open(path)
    mode = im.mode
    if mode == "L":
        return np.asarray(im, dtype=np.float32) / 255.0
    if mode == "1":
        return np.asarray(im, dtype=np.float32)
    if mode == "P":
        return (np.asarray(im) > 0).astype(np.float32)
    if mode.startswith("I;16") or mode == "I":
        a = np.asarray(im, dtype=np.float64)
        return a / (65535.0 if mode.startswith("I;16") or a.max() > 255 else 255.0)
    if mode == "F":
        a = np.asarray(im, dtype=np.float64)
        return a if a.max() <= 1.0 else a / 255.0
    if mode in ("RGBA", "LA"):
        a = np.asarray(im.convert("RGBA"))
        colour, alpha = a[..., :3].max(-1), a[..., 3]
        if colour.min() == colour.max() and alpha.min() != alpha.max():
            return alpha.astype(np.float32) / 255.0
        return np.where(alpha > 0, colour, 0).astype(np.float32) / 255.0
    return np.asarray(im.convert("RGB")).max(-1).astype(np.float32) / 255.0


# ---------------------------------------------------------------------------------------------
# Boxes


def orient_box(box: Sequence[float], orientation: int, raw_w: int, raw_h: int) -> Box:
    """Map a box from stored-pixel coordinates to the displayed (EXIF-transposed) image.

    raw_w, raw_h: the stored size. Mirrors Pillow's `exif_transpose` operations.
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    W, H = float(raw_w), float(raw_h)

    def f(x: float, y: float) -> tuple[float, float]:
        return {
            1: (x, y),
            2: (W - x, y),  # mirror left-right
            3: (W - x, H - y),  # rotate 180
            4: (x, H - y),  # mirror top-bottom
            5: (y, x),  # transpose
            6: (H - y, x),  # rotate 90 clockwise
            7: (H - y, W - x),  # transverse
            8: (y, W - x),  # rotate 90 counter-clockwise
        }[orientation]

    (a, b), (c, d) = f(x1, y1), f(x2, y2)
    return (min(a, c), min(b, d), max(a, c), max(b, d))


def mask_box(mask: np.ndarray, threshold: float = MASK_THRESHOLD) -> Box | None:
    """Tight box `[xmin, ymin, xmax+1, ymax+1]` of mask (H, W) pixels above `threshold`; None if
    the mask is empty."""
    ys, xs = np.nonzero(mask > threshold)
    if xs.size == 0:
        return None
    return (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


def check_box(box: Sequence[float], width: int, height: int, name: str = "image") -> Box:
    """Validate a box against a (width, height) photo and clip it to the photo.

    A tolerance of 1% of the longer side (+1 px) allows for rounding; anything further outside,
    empty, inverted or non-finite is a RelposeError.
    """
    try:
        vals = [float(v) for v in box]
    except (TypeError, ValueError, OverflowError):
        msg = f"box for {name} must be 4 numbers [x1, y1, x2, y2], got {box!r}"
        raise RelposeError(msg) from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise RelposeError(f"box for {name} must be 4 finite numbers [x1, y1, x2, y2]: {box!r}")
    x1, y1, x2, y2 = vals
    if x2 - x1 < 1 or y2 - y1 < 1:
        raise RelposeError(f"box for {name} is empty or inverted: {vals} (need x1 < x2, y1 < y2)")
    tol = 0.01 * max(width, height) + 1.0
    if x1 < -tol or y1 < -tol or x2 > width + tol or y2 > height + tol:
        raise RelposeError(
            f"box {[round(v, 1) for v in vals]} for {name} lies outside the {width}x{height} image"
        )
    x1, y1 = max(x1, 0.0), max(y1, 0.0)
    x2, y2 = min(x2, float(width)), min(y2, float(height))
    if x2 - x1 < 1 or y2 - y1 < 1:
        raise RelposeError(f"box for {name} does not overlap the {width}x{height} image")
    return (x1, y1, x2, y2)


def square_box(box: Sequence[float], scale: float = CROP_SCALE) -> Box:
    """Square of side max(w, h) * scale centred on `box` (the paper's crop)."""
    x1, y1, x2, y2 = (float(v) for v in box)
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    half = max(x2 - x1, y2 - y1) * scale / 2
    return (cx - half, cy - half, cx + half, cy + half)


def whole_image_box(width: int, height: int) -> Box:
    """Square of side max(W, H) centred on the photo (the fallback without box or mask)."""
    half = max(width, height) / 2
    return (width / 2 - half, height / 2 - half, width / 2 + half, height / 2 + half)


# ---------------------------------------------------------------------------------------------
# Cropping and normalising


def make_crop(
    image: np.ndarray,
    box: Sequence[float] | None,
    size: int,
    scale: float = CROP_SCALE,
    name: str = "image",
) -> tuple[np.ndarray, Box]:
    """Cut the square network input around `box` -> ((size, size, 3) uint8, square box).

    image: (H, W, 3) uint8. box None -> the whole image (square of side max(W, H), no `scale`).
    Outside the photo the crop is black. Resampling: Pillow BICUBIC (antialiased when shrinking).
    """
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise RelposeError(f"{name}: expected an (H, W, 3) uint8 image, got {image.shape}")
    if size < 1:
        raise RelposeError(f"crop size must be positive, got {size}")
    h, w = image.shape[:2]
    if box is None:
        sq = whole_image_box(w, h)
    else:
        sq = square_box(check_box(box, w, h, name), scale)
    return cut_square(image, sq, size), sq


def cut_square(image: np.ndarray, sq: Sequence[float], size: int) -> np.ndarray:
    """The (size, size, 3) uint8 crop of the square `sq` (x1, y1, x2, y2, may pass the photo's
    edges: black there) of an (H, W, 3) uint8 image, Pillow BICUBIC (antialiased)."""
    ix1, iy1 = math.floor(sq[0]), math.floor(sq[1])
    ix2, iy2 = math.ceil(sq[2]), math.ceil(sq[3])
    region = Image.fromarray(image).crop((ix1, iy1, ix2, iy2))  # black outside the photo
    sub = (sq[0] - ix1, sq[1] - iy1, sq[2] - ix1, sq[3] - iy1)
    out = region.resize((size, size), Image.Resampling.BICUBIC, box=sub, reducing_gap=3.0)
    return np.asarray(out, dtype=np.uint8).copy()


def to_tensor(crops: Sequence[np.ndarray]) -> Tensor:
    """List of (S, S, 3) uint8 crops -> (N, 3, S, S) float32, ImageNet-normalised."""
    import torch  # here, so reading photos (and `relpose solve`'s geometry) needs no torch

    if len(crops) == 0:
        raise RelposeError("no images to convert")
    arr = np.stack([np.asarray(c) for c in crops]).astype(np.float32) / 255.0
    x = torch.from_numpy(arr).permute(0, 3, 1, 2).contiguous()
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(1, 3, 1, 1)
    return (x - mean) / std
