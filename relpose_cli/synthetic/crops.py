"""The inference crop applied to renders (square box around the object, jittered, resized) and
camera-like degradations (`Degrade`: noise, blur, JPEG), plus the intrinsics of a crop.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def mask_box(alpha: np.ndarray, thresh: float = 0.5) -> np.ndarray | None:
    """Tight box [x1, y1, x2, y2] (pixel edges) of alpha > thresh, or None when empty."""
    ys = np.flatnonzero(alpha.max(1) > thresh)
    xs = np.flatnonzero(alpha.max(0) > thresh)
    if len(xs) == 0:
        return None
    return np.array([xs[0], ys[0], xs[-1] + 1, ys[-1] + 1], np.float64)


def jitter_box(
    box: np.ndarray, rng: np.random.Generator, scale: tuple[float, float] = (1.1, 1.2),
    shift: float = 0.07,
) -> np.ndarray:
    """Square box around `box`: side = max(w, h) · U(scale), centre shifted by ±shift · side.

    The shift is clipped to the margin on each axis, so the object always stays inside.
    """
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    w, h = box[2] - box[0], box[3] - box[1]
    side = max(w, h) * rng.uniform(*scale)
    mx, my = (side - w) / 2, (side - h) / 2
    cx += float(np.clip(rng.uniform(-shift, shift) * side, -mx, mx))
    cy += float(np.clip(rng.uniform(-shift, shift) * side, -my, my))
    return np.array([cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2])


def pixel_square(box: np.ndarray) -> tuple[int, int, int]:
    """The square `box` rounded outward to whole pixels: origin (floor x1, floor y1) and side
    (ceil of the larger extent from it, at least 1); the crop every crop helper cuts."""
    x1, y1 = math.floor(box[0]), math.floor(box[1])
    return x1, y1, max(math.ceil(max(box[2] - x1, box[3] - y1)), 1)


def crop_resize(img: np.ndarray, box: np.ndarray, size: int) -> np.ndarray:
    """Crop the square `box` (outward-rounded to whole pixels; zero padding outside the image,
    as PIL's crop does) and resize to (size, size)."""
    x1, y1, side = pixel_square(box)
    x2, y2 = x1 + side, y1 + side
    h, w = img.shape[:2]
    pad = max(0, -x1, -y1, x2 - w, y2 - h)
    if pad:
        img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
        x1, y1, x2, y2 = x1 + pad, y1 + pad, x2 + pad, y2 + pad
    crop = img[y1:y2, x1:x2]
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    return cv2.resize(crop, (size, size), interpolation=interp)


class Degrade:
    """Camera-like degradations with per-sequence parameters: colour jitter, blur, noise, JPEG."""

    def __init__(self, rng: np.random.Generator, strength: float = 1.0) -> None:
        self.rng = rng
        self.s = strength
        self.gain = 1 + rng.uniform(-0.2, 0.2) * strength
        self.white = 1 + rng.uniform(-0.06, 0.06, 3) * strength
        self.contrast = 1 + rng.uniform(-0.2, 0.2) * strength
        self.sat = 1 + rng.uniform(-0.3, 0.3) * strength
        self.blur = rng.uniform(0.3, 1.0) if rng.random() < 0.35 * strength else 0.0
        self.noise = rng.uniform(0, 5) * strength
        self.jpeg = int(rng.integers(50, 96)) if rng.random() < 0.85 * strength else 0

    def __call__(self, img: np.ndarray) -> np.ndarray:
        """(S, S, 3) uint8 or float -> degraded (S, S, 3) uint8."""
        rng = self.rng
        x = img.astype(np.float32)
        if self.s > 0:
            x = x * (self.gain * self.white * (1 + rng.uniform(-0.03, 0.03)))
            mean = x.mean()
            x = (x - mean) * self.contrast + mean
            grey = x.mean(-1, keepdims=True)
            x = (x - grey) * self.sat + grey
            if self.blur > 0:
                x = cv2.GaussianBlur(x, (0, 0), self.blur)
            if self.noise > 0:
                x = x + rng.normal(0, self.noise, x.shape).astype(np.float32)
        out = np.clip(x, 0, 255).astype(np.uint8)
        if self.jpeg:
            q = int(np.clip(self.jpeg + rng.integers(-5, 6), 20, 100))
            ok, enc = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
            if ok:
                out = cv2.imdecode(enc, cv2.IMREAD_COLOR)[..., ::-1]
        return np.ascontiguousarray(out)


def crop_intrinsics(K: np.ndarray, box: np.ndarray, size: int) -> np.ndarray:
    """K (3, 3) of a (size, size) crop of the square `box` of a frame with intrinsics K.

    The box is rounded outward to whole pixels as `crop_resize` cuts it (`pixel_square`), then
    scaled to `size`.
    """
    x1, y1, side = pixel_square(box)
    s = size / side
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, 2] -= x1
    out[1, 2] -= y1
    out[:2] *= s
    return out
