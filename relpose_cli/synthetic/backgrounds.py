"""Backgrounds of renders: plain, gradient, noise and photo crops (Debian's wallpapers in
PHOTO_DIRS), a backdrop that moves with the world, and the object's ground shadow.
"""

from __future__ import annotations

import functools
import glob
import math
import os
from pathlib import Path

import cv2
import numpy as np

from relpose_cli.synthetic.meshes import cache_dir
from relpose_cli.synthetic.render import Part, RenderObject
from relpose_cli.synthetic.textures import random_color

PHOTO_DIRS = ("/usr/share/backgrounds", "/usr/share/wallpapers")

@functools.lru_cache(maxsize=1)
def _photo_paths() -> tuple[str, ...]:
    paths: list[str] = []
    for d in PHOTO_DIRS:
        for ext in ("jpg", "jpeg", "png", "webp"):
            paths += glob.glob(os.path.join(d, "**", f"*.{ext}"), recursive=True)
    return tuple(sorted(paths))


def photo_background_count() -> int:
    """How many background photos this machine has (PHOTO_DIRS): without any, renders use
    plain, gradient and noise backgrounds only, so they differ from renders made with them."""
    return len(_photo_paths())


@functools.lru_cache(maxsize=64)
def _photo(path: str) -> np.ndarray | None:
    """A background photo (H, W, 3) RGB, at most 640 px; downscaled copies are kept on disk."""

    small = cache_dir().parent / "backgrounds" / (
        Path(path).stem + f"_{abs(hash_str(path)) % 10**8}.jpg")
    img = cv2.imread(str(small), cv2.IMREAD_COLOR) if small.exists() else None
    if img is None:
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            return None
        s = 640 / max(img.shape[:2])
        if s < 1:
            img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
        try:
            small.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(small), img, [cv2.IMWRITE_JPEG_QUALITY, 92])
        except OSError:
            pass
    return img[..., ::-1].copy()


def hash_str(s: str) -> int:
    """Stable integer hash of a string."""
    import hashlib

    return int.from_bytes(hashlib.sha256(s.encode()).digest()[:6], "little")


def _gradient(rng: np.random.Generator, size: int) -> np.ndarray:

    a, b = random_color(rng, (0.0, 0.5)), random_color(rng, (0.0, 0.5))
    ang = rng.uniform(0, 2 * math.pi)
    y, x = np.mgrid[0:size, 0:size] / size - 0.5
    s = np.clip(x * math.cos(ang) + y * math.sin(ang) + 0.5, 0, 1)[..., None]
    return (a * s + b * (1 - s)) * 255


def _noise_bg(rng: np.random.Generator, size: int) -> np.ndarray:

    k = int(rng.integers(2, 10))
    small = rng.random((k, k, 3)).astype(np.float32)
    big = cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    base = random_color(rng, (0.0, 0.6))
    amp = rng.uniform(0.2, 0.6)
    img = base * (1 - amp) + big * amp + rng.normal(0, 0.02, (size, size, 1))
    return np.clip(img, 0, 1) * 255


def _photo_bg(rng: np.random.Generator, size: int) -> np.ndarray | None:
    paths = _photo_paths()
    if not paths:
        return None
    img = _photo(paths[int(rng.integers(len(paths)))])
    if img is None:
        return None
    h, w = img.shape[:2]
    side = int(min(h, w) * rng.uniform(0.3, 1.0))
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = img[y0:y0 + side, x0:x0 + side]
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    out = cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32)
    return out * rng.uniform(0.6, 1.1) + rng.uniform(-20, 20, 3)


def background(rng: np.random.Generator, size: int, style: str, base: np.ndarray) -> np.ndarray:
    """Background (size, size, 3) float in [0, 255] of `style` (plain|gradient|noise|photo)."""
    if style == "photo":
        img = _photo_bg(rng, size)
        if img is not None:
            return np.clip(img, 0, 255)
        style = "noise"
    if style == "gradient":
        return _gradient(rng, size)
    if style == "noise":
        return _noise_bg(rng, size)
    col = np.clip(base + rng.normal(0, 8, 3), 0, 255)
    return np.broadcast_to(col, (size, size, 3)).astype(np.float32)


class Backdrop:
    """A per-sequence panorama (4 frames wide) that views sample by azimuth and elevation.

    Consecutive views around the object see neighbouring parts of one consistent scene, as in a
    real capture; styles: plain, gradient, noise, photo (falls back to noise without photos).
    """

    def __init__(self, rng: np.random.Generator, frame: int, style: str) -> None:
        self.frame = frame
        h, w = int(frame * 1.4), 4 * frame
        img = None
        if style == "photo":
            half = _photo_bg(rng, h)
            if half is not None:
                half = cv2.resize(half, (w // 2, h), interpolation=cv2.INTER_LINEAR)
                img = np.concatenate([half, half[:, ::-1]], 1)  # mirrored: wraps seamlessly
            else:
                style = "noise"
        if img is None and style == "noise":
            tile = _noise_bg(rng, h)
            tile = cv2.resize(tile.astype(np.float32), (w // 2, h))
            img = np.concatenate([tile, tile[:, ::-1]], 1)
        if img is None and style == "gradient":

            top, bottom = random_color(rng, (0.0, 0.5)), random_color(rng, (0.0, 0.5))
            y = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
            s = np.clip((y - rng.uniform(0.3, 0.7)) * rng.uniform(2, 8) + 0.5, 0, 1)
            img = np.broadcast_to((top * (1 - s) + bottom * s) * 255, (h, w, 3))
            img = img * (1 + 0.08 * np.sin(np.linspace(0, 4 * np.pi, w))[None, :, None])
        if img is None:  # plain

            col = random_color(rng, (0.0, 0.5)) * 255
            img = np.broadcast_to(col, (h, w, 3)) * (1 + rng.normal(0, 0.01, (h, 1, 1)))
        self.img = np.ascontiguousarray(img, dtype=np.float32)
        self.phase = rng.uniform(0, 2 * math.pi)

    def view(self, R: np.ndarray) -> np.ndarray:
        """The (frame, frame, 3) float32 window seen by camera R (looking at the origin)."""
        h, w = self.img.shape[:2]
        c = -R[2]  # camera centre direction (world)
        az = math.atan2(c[1], c[0]) + self.phase
        el = math.asin(float(np.clip(c[2], -1, 1)))
        x0 = int((az / (2 * math.pi)) % 1.0 * w)
        y0 = int(np.clip((0.5 - el / math.pi) * (h - self.frame), 0, h - self.frame))
        cols = np.arange(x0, x0 + self.frame) % w
        return self.img[y0:y0 + self.frame][:, cols]


def shadow_object(obj: RenderObject, light: np.ndarray) -> RenderObject | None:
    """The object's vertices squashed onto the ground plane (its lowest z) along `light`."""

    if light[2] < 0.35:
        return None
    z0 = float(obj.vertices()[:, 2].min()) - 1e-3
    parts = []
    for p in obj.parts:
        q = p.positions.astype(np.float64)
        q = q - light[None] * ((q[:, 2:3] - z0) / light[2])
        parts.append(Part(q.astype(np.float32), p.normals, p.faces, base_color=(0, 0, 0)))
    return RenderObject(parts, obj.name + "#shadow")
