"""Procedural colours and textures (rings, stripes, checkers, noise, dots, labels, wood) for
the procedural objects and the meshes' random re-texturing; `ASYM_TEXTURES` break symmetry."""

from __future__ import annotations

import colorsys
import functools
from collections.abc import Callable

import cv2
import numpy as np
from PIL import Image, ImageDraw, ImageFont

TEX = 128  # procedural texture size (pixels)


def random_color(rng: np.random.Generator, sat: tuple[float, float] = (0.2, 0.9)) -> np.ndarray:
    """A random RGB colour (3,) in [0, 1], avoiding near-black."""
    h = rng.random()
    s = rng.uniform(*sat)
    v = rng.uniform(0.4, 0.95)
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def _u8(c: np.ndarray) -> tuple[int, int, int]:
    return tuple(int(x) for x in np.clip(np.asarray(c) * 255, 0, 255))  # type: ignore[return-value]


def tex_rings(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Horizontal bands (vary with texture v only): keeps rotational symmetry about Z."""
    n = n or int(rng.integers(2, 7))
    cols = [random_color(rng) for _ in range(int(rng.integers(2, 4)))]
    edges = np.sort(rng.random(n))
    v = (np.arange(TEX) + 0.5) / TEX
    idx = np.searchsorted(edges, v) % len(cols)
    row = np.stack([cols[i] for i in idx])
    return (np.repeat(row[:, None], TEX, 1) * 255).astype(np.uint8)


def tex_stripes(rng: np.random.Generator) -> np.ndarray:
    """Slanted or vertical stripes of 2-3 colours."""
    cols = np.stack([random_color(rng) for _ in range(int(rng.integers(2, 4)))])
    a = rng.uniform(0, np.pi)
    freq = int(rng.integers(2, 9))
    y, x = np.mgrid[0:TEX, 0:TEX] / TEX
    s = (np.cos(a) * x + np.sin(a) * y) * freq
    idx = np.floor(s).astype(int) % len(cols)
    return (cols[idx] * 255).astype(np.uint8)


def tex_checker(rng: np.random.Generator) -> np.ndarray:
    """Checkerboard, two colours."""
    a, b = random_color(rng), random_color(rng)
    n = int(rng.choice([2, 4, 6, 8]))
    y, x = np.mgrid[0:TEX, 0:TEX] * n // TEX
    m = ((x + y) % 2).astype(bool)[..., None]
    return (np.where(m, a, b) * 255).astype(np.uint8)


def tex_noise(rng: np.random.Generator) -> np.ndarray:
    """Smooth value noise between two colours (marble / camouflage look)."""
    a, b = random_color(rng), random_color(rng)
    k = int(rng.integers(3, 12))
    small = rng.random((k, k)).astype(np.float32)
    big = cv2.resize(small, (TEX, TEX), interpolation=cv2.INTER_CUBIC)
    big = np.clip(big, 0, 1)[..., None]
    fine = rng.random((TEX, TEX, 1)) * 0.15
    return (np.clip(a * big + b * (1 - big) + fine - 0.07, 0, 1) * 255).astype(np.uint8)


def tex_dots(rng: np.random.Generator) -> np.ndarray:
    """Random dots of a few colours on a background."""
    img = Image.new("RGB", (TEX, TEX), _u8(random_color(rng)))
    d = ImageDraw.Draw(img)
    cols = [_u8(random_color(rng)) for _ in range(3)]
    for _ in range(int(rng.integers(5, 25))):
        x, y = rng.uniform(0, TEX, 2)
        r = rng.uniform(3, 14)
        d.ellipse([x - r, y - r, x + r, y + r], fill=cols[int(rng.integers(3))])
    return np.asarray(img)


@functools.lru_cache(maxsize=8)
def _font(size: int) -> ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def tex_label(rng: np.random.Generator, size: int = TEX * 2) -> np.ndarray:
    """A 'product label': background, a band, a few letters and shapes (strongly asymmetric)."""
    bg = random_color(rng)
    img = Image.new("RGB", (size, size), _u8(bg))
    d = ImageDraw.Draw(img)
    if rng.random() < 0.7:
        y0 = rng.uniform(0.2, 0.6) * size
        d.rectangle([0, y0, size, y0 + rng.uniform(0.1, 0.3) * size], fill=_u8(random_color(rng)))
    for _ in range(int(rng.integers(1, 4))):
        shape = rng.integers(3)
        x, y = rng.uniform(0, size, 2)
        r = rng.uniform(0.05, 0.18) * size
        col = _u8(random_color(rng))
        if shape == 0:
            d.ellipse([x - r, y - r, x + r, y + r], fill=col)
        elif shape == 1:
            d.rectangle([x - r, y - r / 2, x + r, y + r / 2], fill=col)
        else:
            d.polygon([(x, y - r), (x + r, y + r), (x - r, y + r)], fill=col)
    letters = "ABCDEFGHJKLMNPQRSTUVWXYZ0123456789"
    for _ in range(int(rng.integers(1, 4))):
        word = "".join(rng.choice(list(letters), int(rng.integers(1, 6))))
        fs = int(rng.uniform(0.08, 0.25) * size)
        col = _u8(np.clip(1 - bg + rng.uniform(-0.2, 0.2, 3), 0, 1))
        d.text(tuple(rng.uniform(0, 0.7, 2) * size), word, fill=col, font=_font(fs))
    return np.asarray(img)


def tex_wood(rng: np.random.Generator) -> np.ndarray:
    """Wood-like grain: distorted stripes in browns."""
    base = np.array(colorsys.hsv_to_rgb(rng.uniform(0.05, 0.11), rng.uniform(0.4, 0.8), 0.7))
    y, x = np.mgrid[0:TEX, 0:TEX] / TEX
    warp = cv2.resize(rng.random((4, 4)).astype(np.float32), (TEX, TEX), cv2.INTER_CUBIC)
    g = 0.5 + 0.5 * np.sin((x * rng.uniform(10, 30) + 3 * warp) * np.pi)
    img = base * (0.65 + 0.35 * g[..., None])
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


ASYM_TEXTURES: list[Callable[[np.random.Generator], np.ndarray]] = [
    tex_label, tex_label, tex_checker, tex_noise, tex_stripes, tex_dots,
]
