"""Automatic object boxes for photo sets that come without boxes or masks (one job: photo -> box).

Why: the network sees a square crop around the object; without a box the whole photo is used,
and on real photos that costs much accuracy. Everything here runs offline on a CPU, on a small
working copy of each photo (WORK_SIDE px on the longer side, decoded at reduced scale).

How (measured in bench/autobox.py, RESULTS.md "Automatic boxes"):
1. Per photo, OpenCV GrabCut started from a centred rectangle (RECT_MARGIN from each border):
   good when the object is clearly inside the frame.
2. The set's consensus: in an object-centred capture the object stays near the centre of every
   view at a similar size while the background moves, so the per-coordinate median of the
   step-1 boxes (in units of the image size) is where the object should be.
3. Where a photo's step-1 box disagrees with the consensus (IoU < AGREE_IOU; e.g. GrabCut
   collapsed because the object fills the frame), a second GrabCut is started from a set-wide
   colour prior: colours frequent in the centre of *all* photos and rare on their borders are
   object colours. The candidate closer to the consensus wins.
4. `implausible` checks the result (tiny, touching all four borders, far from the set's size);
   `auto_boxes` then uses the whole image for that photo with one warning line.

Boxes are (x1, y1, x2, y2) in pixel-edge coordinates of the displayed (EXIF-rotated) photo, like
every box in `relpose_cli.data.images`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from relpose_cli.data.images import UNREADABLE, Box, _to_rgb8, image_info, unreadable
from relpose_cli.errors import RelposeError
from relpose_cli.log import logger

WORK_SIDE = 160  # longer side of the working image (px); GrabCut's cost grows with its area
RECT_MARGIN = 0.05  # GrabCut's initial rectangle leaves this fraction of each side outside
GC_ITERATIONS = 3
PRIOR_THRESHOLD = 0.5  # colour prior above which a pixel inside the rectangle starts as object
AGREE_IOU = 0.6  # below this IoU with the set's consensus a photo gets the colour-prior try
KEEP_COMPONENT = 0.15  # foreground components at least this fraction of the largest are kept
COLOUR_BINS = 16  # per RGB channel, for the set-wide colour prior
CENTRE_RADIUS = 0.25  # the "centre" of a photo: an ellipse of this fraction of its size
BORDER_WIDTH = 0.06  # the "border" of a photo: a strip of this fraction of its longer side
MIN_SIDE_FRACTION = 0.04  # guard: a box narrower or lower than this fraction of the photo
MIN_AREA_FRACTION = 0.01  # guard: or smaller in area than this fraction is "tiny"
SIZE_RATIO = 4.0  # guard: area this many times above/below the set's median is an outlier
MODES = ("auto", "whole")


@dataclass
class SmallImage:
    """A photo's working copy: (h, w, 3) uint8 RGB and the displayed size (W, H) it stands for."""

    pixels: np.ndarray
    width: int
    height: int

    def to_full(self, box: Box) -> Box:
        """A box in working-image pixels -> the same box in displayed-photo pixels."""
        sx = self.width / self.pixels.shape[1]
        sy = self.height / self.pixels.shape[0]
        return (box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy)


def check_mode(mode: str) -> str:
    """Validate a `--box` value (auto | whole); returns it lower-cased."""
    m = str(mode).lower()
    if m not in MODES:
        raise RelposeError(f"unknown --box {mode!r}; choose auto or whole")
    return m


# ---------------------------------------------------------------------------------------------
# Reading


def read_small(path: str | Path, side: int = WORK_SIDE) -> SmallImage:
    """Read a photo as displayed (EXIF applied, alpha on white) at about `side` px on its longer
    side. JPEGs are decoded at reduced scale (Pillow `draft`), which is most of the speed. Each
    file version is decoded once per size (the boxes and `background.still_background` both
    look at the same small copies); every caller gets its own array."""
    path = Path(path)
    width, height, _ = image_info(path)  # displayed size; RelposeError if unreadable
    st = path.stat()
    small = _read_small(str(path.resolve()), st.st_mtime_ns, st.st_size, side)
    return SmallImage(small.pixels.copy(), int(width), int(height))


@functools.lru_cache(maxsize=1024)
def _read_small(path: str, mtime_ns: int, size: int, side: int) -> SmallImage:
    try:
        with Image.open(path) as im:
            scale = side / max(im.size)
            im.draft("RGB", (max(1, math.ceil(im.size[0] * scale)),
                             max(1, math.ceil(im.size[1] * scale))))
            im.load()
            try:
                small = ImageOps.exif_transpose(im)
            except Exception:  # a broken EXIF block: keep the stored orientation, like read_image
                small = im.copy()
    except UNREADABLE as e:
        raise unreadable(path, e) from None
    small = Image.fromarray(_to_rgb8(small))
    small.thumbnail((side, side), Image.Resampling.BILINEAR)
    return SmallImage(np.asarray(small, dtype=np.uint8), 0, 0)


# ---------------------------------------------------------------------------------------------
# Boxes from foreground masks


def iou(a: Sequence[float], b: Sequence[float]) -> float:
    """Intersection over union of two (x1, y1, x2, y2) boxes (0 when either is empty)."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def mask_to_box(foreground: np.ndarray, keep: float = KEEP_COMPONENT) -> Box | None:
    """Box around the largest connected foreground component of an (h, w) bool mask and every
    component at least `keep` times its area (objects such as chairs come apart in pieces).
    None when there is no foreground."""
    import cv2

    n, _, stats, _ = cv2.connectedComponentsWithStats(foreground.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    area = stats[1:, cv2.CC_STAT_AREA]
    comps = stats[1:][area >= keep * area.max()]
    x1, y1 = comps[:, 0].min(), comps[:, 1].min()
    x2 = (comps[:, 0] + comps[:, 2]).max()
    y2 = (comps[:, 1] + comps[:, 3]).max()
    return (float(x1), float(y1), float(x2), float(y2))


def _grabcut(pixels: np.ndarray, mask: np.ndarray, rect: tuple[int, int, int, int] | None,
             iterations: int) -> np.ndarray:
    """Run GrabCut (seeded, so repeatable) -> (h, w) bool foreground."""
    import cv2

    cv2.setRNGSeed(0)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    mode = cv2.GC_INIT_WITH_RECT if rect is not None else cv2.GC_INIT_WITH_MASK
    bgr = np.ascontiguousarray(pixels[..., ::-1])
    cv2.grabCut(bgr, mask, rect, bgd, fgd, iterations, mode)
    return (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)


def grabcut_centre_box(pixels: np.ndarray, prior: np.ndarray | None = None,
                       margin: float = RECT_MARGIN, iterations: int = GC_ITERATIONS
                       ) -> Box | None:
    """GrabCut from a centred rectangle on an (h, w, 3) uint8 image -> box in its pixels or None.

    The strip outside the rectangle is certain background. Without a prior the whole rectangle
    starts as probable object; with a colour prior (h, w) in [0, 1] (`colour_prior`) only its
    pixels above PRIOR_THRESHOLD do, the others start as probable background.
    """
    import cv2

    h, w = pixels.shape[:2]
    mx, my = int(round(w * margin)), int(round(h * margin))
    if w - 2 * mx < 4 or h - 2 * my < 4:
        return None
    if prior is None:
        mask = np.zeros((h, w), np.uint8)
        fg = _grabcut(pixels, mask, (mx, my, w - 2 * mx, h - 2 * my), iterations)
        return _to_border(mask_to_box(fg), mx, my, w, h)
    p = cv2.GaussianBlur(prior.astype(np.float32), (0, 0), 1.5)
    mask = np.full((h, w), cv2.GC_BGD, np.uint8)
    inner = np.where(p > PRIOR_THRESHOLD, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    mask[my:h - my, mx:w - mx] = inner[my:h - my, mx:w - mx]
    if int((mask == cv2.GC_PR_FGD).sum()) < 10:  # no object colour inside: plain rectangle
        return grabcut_centre_box(pixels, None, margin, iterations)
    return _to_border(mask_to_box(_grabcut(pixels, mask, None, iterations)), mx, my, w, h)


def _to_border(box: Box | None, mx: int, my: int, w: int, h: int) -> Box | None:
    """Sides of a GrabCut box that stop at its starting rectangle (mx, my in from each border)
    move out to the photo's border: the strip outside the rectangle is forced background, so
    an object that fills the frame is cut there, not where it ends."""
    if box is None:
        return None
    x1, y1, x2, y2 = box
    return (0.0 if x1 <= mx else x1, 0.0 if y1 <= my else y1,
            float(w) if x2 >= w - mx else x2, float(h) if y2 >= h - my else y2)


# ---------------------------------------------------------------------------------------------
# The set-wide colour prior


def _colour_index(pixels: np.ndarray, bins: int = COLOUR_BINS) -> np.ndarray:
    """(h, w, 3) uint8 -> (h, w) int index of each pixel's RGB histogram bin."""
    q = pixels.astype(np.int32) * bins // 256
    return (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]


def centre_and_border(h: int, w: int, radius: float = CENTRE_RADIUS,
                      border: float = BORDER_WIDTH) -> tuple[np.ndarray, np.ndarray]:
    """(h, w) bool masks: the central ellipse (semi-axes radius·w, radius·h), the border strip."""
    yy, xx = np.mgrid[0:h, 0:w]
    u, v = (xx + 0.5) / w - 0.5, (yy + 0.5) / h - 0.5
    centre = (u / radius) ** 2 + (v / radius) ** 2 <= 1.0
    b = max(1, int(round(border * max(h, w))))
    strip = np.zeros((h, w), bool)
    strip[:b], strip[-b:], strip[:, :b], strip[:, -b:] = True, True, True, True
    return centre, strip


def _smooth_histogram(hist: np.ndarray, bins: int) -> np.ndarray:
    """Blur a flattened bins³ colour histogram by [1, 2, 1] / 4 along each axis."""
    h = hist.reshape(bins, bins, bins)
    for axis in range(3):
        pad = [(0, 0)] * 3
        pad[axis] = (1, 1)
        p = np.pad(h, pad, mode="edge")
        lo = np.take(p, range(0, bins), axis=axis)
        mid = np.take(p, range(1, bins + 1), axis=axis)
        hi = np.take(p, range(2, bins + 2), axis=axis)
        h = 0.25 * lo + 0.5 * mid + 0.25 * hi
    return h.ravel()


def colour_prior(images: Sequence[np.ndarray], bins: int = COLOUR_BINS,
                 leave_one_out: bool = True) -> list[np.ndarray]:
    """Per image an (h, w) float32 map: how much more often its pixel's colour occurs in the
    centre of the set's photos than on their borders, as P(object | colour) in [0, 1].

    Each photo counts equally (histograms are normalised per photo before summing). With
    `leave_one_out` (and two or more photos) a photo's own centre is left out of its map: the
    object's colours recur in the centre of the other views, the colours of whatever happens to
    lie behind the object in this view do not.
    """
    fgs, bg, idx = [], np.zeros(bins**3), []
    for pixels in images:
        q = _colour_index(pixels, bins)
        centre, strip = centre_and_border(*q.shape)
        fgs.append(np.bincount(q[centre], minlength=bins**3) / max(centre.sum(), 1))
        bg += np.bincount(q[strip], minlength=bins**3) / max(strip.sum(), 1)
        idx.append(q)
    total = np.sum(fgs, axis=0)
    bg = _smooth_histogram(bg / max(bg.sum(), 1e-12), bins)
    out = []
    for k, q in enumerate(idx):
        fg = total - fgs[k] if leave_one_out and len(idx) > 1 else total
        fg = _smooth_histogram(fg / max(fg.sum(), 1e-12), bins)
        out.append(((fg + 1e-6) / (fg + bg + 2e-6)).astype(np.float32)[q])
    return out


def grabcut_prior_box(pixels: np.ndarray, prior: np.ndarray,
                      iterations: int = GC_ITERATIONS) -> Box | None:
    """GrabCut started from a colour prior (h, w) in [0, 1] -> box in image pixels or None.

    Pixels with prior > 0.5 start as probable object, the rest as probable background, except
    that the outermost 2 px with a low prior are certain background.
    """
    import cv2

    h, w = prior.shape
    p = cv2.GaussianBlur(prior.astype(np.float32), (0, 0), 1.5)
    mask = np.where(p > 0.5, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    edge = np.zeros((h, w), bool)
    edge[:2], edge[-2:], edge[:, :2], edge[:, -2:] = True, True, True, True
    mask[edge & (p <= 0.5)] = cv2.GC_BGD
    n_fg = int((mask == cv2.GC_PR_FGD).sum())
    if n_fg < 10 or mask.size - n_fg < 10:  # GrabCut needs both models
        return None
    return mask_to_box(_grabcut(pixels, mask, None, iterations))


# ---------------------------------------------------------------------------------------------
# One box per photo of a set


def _normalised(box: Box, pixels: np.ndarray) -> Box:
    h, w = pixels.shape[:2]
    return (box[0] / w, box[1] / h, box[2] / w, box[3] / h)


def consensus_box(boxes: Sequence[Box | None]) -> Box | None:
    """Per-coordinate median of boxes given in units of their image size (None ignored)."""
    valid = [b for b in boxes if b is not None]
    if not valid:
        return None
    m = np.median(np.asarray(valid, dtype=np.float64), axis=0)
    return (float(m[0]), float(m[1]), float(m[2]), float(m[3]))


def estimate_boxes(images: Sequence[SmallImage], agree: float = AGREE_IOU) -> list[Box | None]:
    """Object boxes of one photo set, in displayed-photo pixels (None where nothing was found).

    images: the set's working copies (`read_small`). Steps 1-3 of the module docstring.
    """
    pix = [im.pixels for im in images]
    priors = colour_prior(pix)
    first = [grabcut_centre_box(p, pr) for p, pr in zip(pix, priors, strict=True)]
    norm = [None if b is None else _normalised(b, p) for b, p in zip(first, pix, strict=True)]
    cons = consensus_box(norm)
    chosen: list[Box | None] = list(first)
    for k, p in enumerate(pix):
        mine = 0.0 if norm[k] is None or cons is None else iou(norm[k], cons)
        if cons is not None and mine >= agree:
            continue
        for second in (grabcut_centre_box(p), grabcut_prior_box(p, priors[k])):
            if second is None:
                continue
            theirs = 0.0 if cons is None else iou(_normalised(second, p), cons)
            if chosen[k] is None or cons is None or theirs > mine:
                chosen[k], mine = second, theirs
    return [None if b is None else im.to_full(b) for b, im in zip(chosen, images, strict=True)]


# ---------------------------------------------------------------------------------------------
# The sanity guard and the entry point


def implausible(boxes: Sequence[Box | None], sizes: Sequence[tuple[int, int]],
                ratio: float = SIZE_RATIO) -> list[str | None]:
    """Per box why it cannot be the object ('no object found', 'tiny', 'touches all four
    borders', 'far from the other photos' size'), or None when it is plausible.

    sizes: the photos' (width, height). The size test needs at least three boxes and compares
    each box's share of its photo with the median share of the set.
    """
    reasons: list[str | None] = []
    shares: list[float] = []
    for box, (w, h) in zip(boxes, sizes, strict=True):
        if box is None:
            reasons.append("no object found")
            continue
        bw, bh = box[2] - box[0], box[3] - box[1]
        tol = 0.01 * max(w, h) + 1.0
        share = bw * bh / float(w * h)
        if bw < MIN_SIDE_FRACTION * w or bh < MIN_SIDE_FRACTION * h or share < MIN_AREA_FRACTION:
            reasons.append("tiny")
        elif box[0] <= tol and box[1] <= tol and box[2] >= w - tol and box[3] >= h - tol:
            reasons.append("touches all four borders")
        else:
            reasons.append(None)
            shares.append(share)
    if len(shares) >= 3:
        median = float(np.median(shares))
        for k, (box, (w, h)) in enumerate(zip(boxes, sizes, strict=True)):
            if reasons[k] is None and box is not None:
                share = (box[2] - box[0]) * (box[3] - box[1]) / float(w * h)
                if not 1.0 / ratio <= share / median <= ratio:
                    reasons[k] = "far from the other photos' size"
    return reasons


def auto_boxes(paths: Sequence[str | Path], side: int = WORK_SIDE
               ) -> tuple[list[Box | None], list[str]]:
    """Automatic object boxes of a photo set -> (boxes, sources).

    boxes[k]: (x1, y1, x2, y2) in displayed pixels, or None for the whole image; sources[k]:
    "auto" or "whole" (the guard's fallback, logged as one warning line naming the photo).
    """
    if side < 16:
        raise RelposeError(f"working size for automatic boxes must be at least 16 px, got {side}")
    smalls = [read_small(p, side) for p in paths]
    boxes = estimate_boxes(smalls)
    reasons = implausible(boxes, [(s.width, s.height) for s in smalls])
    out: list[Box | None] = []
    sources: list[str] = []
    for path, box, why, small in zip(paths, boxes, reasons, smalls, strict=True):
        if why is not None or box is None:
            logger.warning("automatic box for %s is implausible (%s): using the whole image",
                           Path(path).name, why)
            out.append(None)
            sources.append("whole")
            continue
        x1, y1 = max(0.0, box[0]), max(0.0, box[1])
        out.append((x1, y1, min(float(small.width), box[2]), min(float(small.height), box[3])))
        sources.append("auto")
    return out, sources
