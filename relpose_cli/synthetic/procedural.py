"""Procedural objects built from trimesh primitives, with procedural textures, from a seed.

Every object is z-up, centred at the origin and scaled into the unit sphere. A category's
builder draws its shape from `rng` and is told which symmetry variant to honour, so the
symmetry of an instance is known without building it (`variant_symmetry`). Symmetry labels are
about the object's +Z axis: "sphere" (any rotation), "inf" (continuous), "4"/"2" (N-fold),
"none". Symmetric variants use plain colours or rings (textures that vary only with height);
the others get asymmetric decals: letters, checkers, noise, slanted stripes, dots.
"""

from __future__ import annotations

import colorsys
import functools
import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
import trimesh
import trimesh.creation as tc
from PIL import Image, ImageDraw, ImageFont

from relpose_cli.synthetic.render import (
    MODE_CYLINDRICAL,
    MODE_SOLID,
    MODE_SPHERICAL,
    MODE_TRIPLANAR,
    Part,
    RenderObject,
)
from relpose_cli.synthetic.spec import ObjectSpec

TEX = 128  # procedural texture size (pixels)


def _seed(*keys: object) -> int:
    """A stable 63-bit seed from any keys (independent of PYTHONHASHSEED)."""
    h = hashlib.sha256("/".join(map(str, keys)).encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


# ----------------------------------------------------------------------------- colours, textures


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


@dataclass
class _Piece:
    """A trimesh mesh plus its material before normalisation."""

    mesh: trimesh.Trimesh
    mode: int = MODE_SOLID
    color: np.ndarray = field(default_factory=lambda: np.array([0.7, 0.7, 0.7]))
    texture: np.ndarray | None = None
    tex_scale: tuple[float, float] = (1.0, 1.0)
    color_fn: Callable[[np.ndarray], np.ndarray] | None = None
    specular: float = 0.15
    smooth: bool = True


def _mat(rng: np.random.Generator, symmetric: bool, mapping: int = MODE_TRIPLANAR) -> dict:
    """Random material: plain/rings when `symmetric`, else sometimes a decal texture."""
    spec = float(rng.choice([0.05, 0.15, 0.35, 0.6]))
    if symmetric:
        if mapping == MODE_CYLINDRICAL and rng.random() < 0.5:
            return dict(mode=MODE_CYLINDRICAL, color=np.ones(3), texture=tex_rings(rng),
                        specular=spec)
        return dict(color=random_color(rng), specular=spec)
    tex = ASYM_TEXTURES[int(rng.integers(len(ASYM_TEXTURES)))](rng)
    scale = (1.0, 1.0) if mapping != MODE_TRIPLANAR else (float(rng.choice([1, 1, 2])),) * 2
    return dict(mode=mapping, color=np.ones(3), texture=tex, tex_scale=scale, specular=spec)


def _solid(rng: np.random.Generator, color: np.ndarray | None = None) -> dict:
    return dict(color=random_color(rng) if color is None else color,
                specular=float(rng.choice([0.05, 0.2, 0.5])))


def _T(x: float = 0, y: float = 0, z: float = 0) -> np.ndarray:
    return trimesh.transformations.translation_matrix([x, y, z])


def _Rx(a: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(a, [1, 0, 0])


def _Ry(a: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(a, [0, 1, 0])


def _Rz(a: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(a, [0, 0, 1])


def _box(x: float, y: float, z: float, T: np.ndarray | None = None) -> trimesh.Trimesh:
    return tc.box((x, y, z), transform=T)


def _cyl(r: float, h: float, T: np.ndarray | None = None, sections: int = 40) -> trimesh.Trimesh:
    return tc.cylinder(radius=r, height=h, sections=sections, transform=T)


def _lathe(profile: np.ndarray, sections: int = 48) -> trimesh.Trimesh:
    """Surface of revolution about Z of a (radius, z) polyline (K, 2)."""
    return tc.revolve(np.asarray(profile, np.float64), sections=sections)


# ----------------------------------------------------------------------------- categories


def _ball(rng, sym):
    m = tc.icosphere(subdivisions=3)
    if sym == "sphere":
        return [_Piece(m, **_solid(rng))]
    if sym == "inf":
        return [_Piece(m, mode=MODE_CYLINDRICAL, color=np.ones(3), texture=tex_rings(rng))]
    return [_Piece(m, **_mat(rng, False, MODE_SPHERICAL))]


def _can(rng, sym):
    r, h = rng.uniform(0.3, 0.6), rng.uniform(0.6, 1.6)
    return [_Piece(_cyl(r, h), **_mat(rng, sym != "none", MODE_CYLINDRICAL))]


def _box_obj(rng, sym):
    if sym == "4":
        s = rng.uniform(0.5, 1.2)
        dims = (s, s, rng.choice([s, rng.uniform(0.3, 1.5)]))
    else:
        dims = tuple(np.sort(rng.uniform(0.25, 1.5, 3))[rng.permutation(3)])
        if abs(dims[0] - dims[1]) < 0.1:
            dims = (dims[0], dims[1] + 0.2, dims[2])
    m = _box(*dims)
    if sym == "none":
        return [_Piece(m, smooth=False, **_mat(rng, False, MODE_TRIPLANAR))]
    return [_Piece(m, smooth=False, **_solid(rng))]


def _bottle(rng, sym):
    r = rng.uniform(0.25, 0.45)
    hb = rng.uniform(0.8, 1.4)
    rn = r * rng.uniform(0.25, 0.45)
    hs = rng.uniform(0.15, 0.4)
    hn = rng.uniform(0.15, 0.4)
    prof = [[0, 0], [r * 0.95, 0], [r, 0.03], [r, hb], [rn, hb + hs], [rn, hb + hs + hn],
            [0, hb + hs + hn]]
    body = _lathe(np.array(prof))
    cap = _cyl(rn * 1.15, 0.12, _T(z=hb + hs + hn + 0.04), sections=24)
    pieces = [_Piece(body, **_mat(rng, sym != "none", MODE_CYLINDRICAL)),
              _Piece(cap, **_solid(rng))]
    return pieces


def _vase(rng, sym):
    h = rng.uniform(1.0, 2.0)
    zs = np.linspace(0, h, 14)
    a, f, ph = rng.uniform(0.05, 0.2), rng.uniform(0.5, 2.0), rng.uniform(0, 6.28)
    rad = rng.uniform(0.3, 0.5) + a * np.sin(zs / h * f * np.pi * 2 + ph)
    prof = np.concatenate([[[0, 0]], np.stack([rad, zs], 1), [[0, h]]])
    return [_Piece(_lathe(prof), **_mat(rng, sym != "none", MODE_CYLINDRICAL))]


def _bowl(rng, sym):
    r = rng.uniform(0.6, 1.0)
    d = rng.uniform(0.35, 0.6)
    th = np.linspace(0, np.pi / 2, 10)
    outer = np.stack([r * np.sin(th) + 0.001, d - d * np.cos(th)], 1)
    ti = th[::-1]
    inner = np.stack([(r - 0.05) * np.sin(ti) + 0.001, d + 0.05 - d * np.cos(ti)], 1)
    prof = np.concatenate([[[0, 0]], outer[1:], [[r, d + 0.05]], inner, [[0, 0.05]]])
    return [_Piece(_lathe(prof), **_mat(rng, sym != "none", MODE_CYLINDRICAL))]


def _pawn(rng, sym):
    r = rng.uniform(0.35, 0.5)
    prof = [[0, 0], [r, 0], [r, 0.12], [r * 0.7, 0.2], [r * 0.35, 0.7], [r * 0.6, 0.78],
            [r * 0.3, 0.86], [0, 0.86]]
    body = _lathe(np.array(prof))
    head = tc.icosphere(2, radius=r * 0.55)
    head.apply_translation([0, 0, 0.86 + r * 0.45])
    m = _solid(rng)
    return [_Piece(body, **m), _Piece(head, **m)]


def _traffic_cone(rng, sym):
    h = rng.uniform(1.0, 1.6)
    r = rng.uniform(0.25, 0.4)
    cone = tc.cone(r, h, sections=40, transform=_T(z=0.05))
    base = _box(r * 2.6, r * 2.6, 0.1, _T(z=0.0))
    mat = dict(mode=MODE_CYLINDRICAL, color=np.ones(3), texture=tex_rings(rng))
    if rng.random() < 0.4:
        mat = _solid(rng)
    return [_Piece(cone, **mat), _Piece(base, smooth=False, **_solid(rng))]


def _donut(rng, sym):
    R, r = rng.uniform(0.6, 0.8), rng.uniform(0.2, 0.35)
    m = tc.torus(R, r, major_sections=48, minor_sections=24)
    if sym == "inf":
        return [_Piece(m, **_solid(rng))]
    return [_Piece(m, **_mat(rng, False, MODE_SPHERICAL))]


def _pill(rng, sym):
    r, h = rng.uniform(0.2, 0.4), rng.uniform(0.6, 1.4)
    m = tc.capsule(height=h, radius=r, count=[24, 24])
    a, b = random_color(rng), random_color(rng)

    def fn(p: np.ndarray) -> np.ndarray:
        return np.where((p[:, 2:3] > 0), a, b)

    return [_Piece(m, color=np.ones(3), color_fn=fn, specular=0.4)]


def _ring_stack(rng, sym):
    n = int(rng.integers(3, 7))
    pieces, z = [], 0.0
    for k in range(n):
        rr = 0.6 * (1 - 0.12 * k) * rng.uniform(0.9, 1.05)
        hh = rng.uniform(0.12, 0.2)
        ring = tc.torus(rr - hh / 2, hh / 2, transform=_T(z=z + hh / 2), major_sections=40,
                        minor_sections=12)
        pieces.append(_Piece(ring, **_solid(rng)))
        z += hh
    pieces.append(_Piece(_cyl(0.08, z + 0.2, _T(z=(z + 0.2) / 2)), **_solid(rng)))
    pieces.append(_Piece(_cyl(0.7, 0.08, _T(z=-0.04)), **_solid(rng)))
    return pieces


def _dumbbell(rng, sym):
    L = rng.uniform(0.8, 1.4)
    rw = rng.uniform(0.2, 0.4)
    ww = rng.uniform(0.12, 0.3)
    bar = _cyl(0.06, L + 2 * ww, _Ry(np.pi / 2))
    wm = _solid(rng)
    pieces = [_Piece(bar, **_solid(rng))]
    for s in (-1, 1):
        pieces.append(_Piece(_cyl(rw, ww, _T(x=s * (L / 2)) @ _Ry(np.pi / 2)), **wm))
    return pieces


def _mug(rng, sym):
    r, h = rng.uniform(0.35, 0.5), rng.uniform(0.6, 1.0)
    wall = tc.annulus(r - 0.04, r, h, sections=48, transform=_T(z=h / 2))
    bottom = _cyl(r - 0.02, 0.05, _T(z=0.025))
    hr = h * rng.uniform(0.25, 0.35)
    handle = tc.torus(hr, 0.04, major_sections=32, minor_sections=12,
                      transform=_T(x=r, z=h / 2) @ _Rx(np.pi / 2))
    body = _mat(rng, rng.random() < 0.5, MODE_CYLINDRICAL)
    return [_Piece(wall, **body), _Piece(bottom, **body), _Piece(handle, **_solid(
        rng, body["color"] if body.get("texture") is None else None))]


def _table(rng, sym):
    w = rng.uniform(0.8, 1.4)
    d = w if sym == "4" else w * rng.uniform(0.5, 0.8)
    h = rng.uniform(0.6, 1.0)
    top_t = rng.uniform(0.04, 0.1)
    wood = rng.random() < 0.5
    top_mat = dict(mode=MODE_TRIPLANAR, color=np.ones(3), texture=tex_wood(rng)) if wood \
        else _solid(rng)
    leg_mat = _solid(rng)
    pieces = [_Piece(_box(w, d, top_t, _T(z=h - top_t / 2)), smooth=False, **top_mat)]
    lr = rng.uniform(0.025, 0.06)
    round_legs = rng.random() < 0.5
    for sx in (-1, 1):
        for sy in (-1, 1):
            T = _T(sx * (w / 2 - 2 * lr), sy * (d / 2 - 2 * lr), (h - top_t) / 2)
            leg = _cyl(lr, h - top_t, T, 16) if round_legs else _box(2 * lr, 2 * lr, h - top_t, T)
            pieces.append(_Piece(leg, smooth=round_legs, **leg_mat))
    if sym == "none":
        pieces.append(_Piece(_box(w * 0.4, 0.02, h * 0.12, _T(0, -d / 2, h - top_t - h * 0.07)),
                             smooth=False, **_solid(rng)))
    return pieces


def _chair(rng, sym):
    w, h = rng.uniform(0.6, 0.9), rng.uniform(0.5, 0.7)
    hb = rng.uniform(0.4, 0.8)
    mat = dict(mode=MODE_TRIPLANAR, color=np.ones(3), texture=tex_wood(rng)) \
        if rng.random() < 0.5 else _solid(rng)
    seat = _solid(rng) if rng.random() < 0.5 else mat
    pieces = [_Piece(_box(w, w, 0.06, _T(z=h)), smooth=False, **seat)]
    lr = 0.03
    for sx in (-1, 1):
        for sy in (-1, 1):
            pieces.append(_Piece(_box(2 * lr, 2 * lr, h, _T(sx * (w / 2 - lr), sy * (w / 2 - lr),
                                                            h / 2)), smooth=False, **mat))
    pieces.append(_Piece(_box(w, 0.05, hb, _T(0, w / 2 - 0.025, h + hb / 2)), smooth=False, **mat))
    return pieces


def _lamp(rng, sym):
    base_r = rng.uniform(0.25, 0.4)
    ph = rng.uniform(0.8, 1.4)
    metal = _solid(rng)
    pieces = [_Piece(_cyl(base_r, 0.06, _T(z=0.03)), **metal),
              _Piece(_cyl(0.03, ph, _T(z=ph / 2), 16), **metal)]
    shade_h = rng.uniform(0.3, 0.5)
    if sym == "none":
        arm = rng.uniform(0.2, 0.45)
        pieces.append(_Piece(_cyl(0.025, arm, _T(x=arm / 2, z=ph) @ _Ry(np.pi / 2), 16), **metal))
        shade = tc.cone(rng.uniform(0.18, 0.3), shade_h, sections=32,
                        transform=_T(x=arm, z=ph + 0.05) @ _Rx(np.pi))
    else:
        prof = [[0.12, 0], [0.35, -shade_h], [0.36, -shade_h], [0.13, 0.0]]
        shade = _lathe(np.array(prof) * rng.uniform(0.9, 1.2))
        shade.apply_translation([0, 0, ph + shade_h * 0.8])
    pieces.append(_Piece(shade, **_solid(rng)))
    return pieces


def _car(rng, sym):
    L, W, H = rng.uniform(1.2, 1.8), rng.uniform(0.6, 0.8), rng.uniform(0.25, 0.4)
    wr = rng.uniform(0.14, 0.2)
    body_mat = _solid(rng, random_color(rng, (0.6, 1.0)))
    pieces = [_Piece(_box(L, W, H, _T(z=wr + H / 2)), smooth=False, **body_mat)]
    cl = L * rng.uniform(0.4, 0.6)
    cx = rng.uniform(-0.2, 0.05) * L
    pieces.append(_Piece(_box(cl, W * 0.9, H * 0.8, _T(cx, 0, wr + H + H * 0.4)), smooth=False,
                         **_solid(rng, np.array([0.25, 0.3, 0.38]) * rng.uniform(0.6, 1.4))))
    tyre = _solid(rng, np.full(3, 0.12))
    for sx in (-1, 1):
        for sy in (-1, 1):
            T = _T(sx * L * 0.32, sy * W / 2, wr) @ _Rx(np.pi / 2)
            pieces.append(_Piece(_cyl(wr, 0.12, T, 20), **tyre))
    for sy in (-1, 1):
        pieces.append(_Piece(_box(0.03, 0.12, 0.06, _T(L / 2, sy * W * 0.32, wr + H * 0.6)),
                             smooth=False, **_solid(rng, np.array([1.0, 0.95, 0.6]))))
    return pieces


def _house(rng, sym):
    w, d, h = rng.uniform(0.8, 1.3), rng.uniform(0.7, 1.1), rng.uniform(0.6, 1.0)
    rh = rng.uniform(0.3, 0.6)
    walls = _box(w, d, h, _T(z=h / 2))
    # triangular prism roof: ridge along x
    v = np.array([[-w / 2 - 0.05, -d / 2 - 0.08, h], [w / 2 + 0.05, -d / 2 - 0.08, h],
                  [w / 2 + 0.05, d / 2 + 0.08, h], [-w / 2 - 0.05, d / 2 + 0.08, h],
                  [-w / 2 - 0.05, 0, h + rh], [w / 2 + 0.05, 0, h + rh]])
    f = np.array([[0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [0, 4, 3], [1, 2, 5],
                  [0, 3, 2], [0, 2, 1]])
    roof = trimesh.Trimesh(v, f, process=False)
    pieces = [_Piece(walls, smooth=False, **_solid(rng)),
              _Piece(roof, smooth=False, **_solid(rng))]
    dx = rng.uniform(-0.25, 0.25) * w
    pieces.append(_Piece(_box(0.22, 0.03, 0.4, _T(dx, -d / 2, 0.2)), smooth=False,
                         **_solid(rng)))
    win = _solid(rng, np.array([0.6, 0.75, 0.9]))
    for _ in range(int(rng.integers(1, 4))):
        side = rng.integers(3)
        z = rng.uniform(0.45, 0.75) * h
        if side == 0:
            T = _T(rng.uniform(-0.35, 0.35) * w, d / 2, z)
            m = _box(0.18, 0.03, 0.18, T)
        else:
            T = _T((1 if side == 1 else -1) * w / 2, rng.uniform(-0.3, 0.3) * d, z)
            m = _box(0.03, 0.18, 0.18, T)
        pieces.append(_Piece(m, smooth=False, **win))
    return pieces


def _robot(rng, sym):
    bw, bh = rng.uniform(0.5, 0.8), rng.uniform(0.6, 1.0)
    legs_h = rng.uniform(0.3, 0.5)
    mat, mat2 = _solid(rng), _solid(rng)
    pieces = [_Piece(_box(bw, bw * 0.6, bh, _T(z=legs_h + bh / 2)), smooth=False, **mat)]
    hs = bw * rng.uniform(0.45, 0.7)
    hz = legs_h + bh + hs / 2 + 0.03
    pieces.append(_Piece(_box(hs, hs, hs, _T(z=hz)), smooth=False, **mat2))
    eye = _solid(rng, np.array([0.95, 0.9, 0.2]))
    for sx in (-1, 1):
        e = tc.icosphere(1, radius=hs * 0.12)
        e.apply_translation([sx * hs * 0.22, -hs / 2, hz + hs * 0.1])
        pieces.append(_Piece(e, **eye))
        pieces.append(_Piece(_box(0.12, 0.12, legs_h, _T(sx * bw * 0.25, 0, legs_h / 2)),
                             smooth=False, **mat2))
        arm_a = rng.uniform(-0.6, 0.6)
        T = _T(sx * (bw / 2 + 0.06), 0, legs_h + bh * 0.75) @ _Ry(arm_a) @ _T(z=-bh * 0.3)
        pieces.append(_Piece(_box(0.1, 0.1, bh * 0.6, T), smooth=False, **mat2))
    return pieces


def _mushroom(rng, sym):
    sh = rng.uniform(0.5, 0.9)
    sr = rng.uniform(0.12, 0.22)
    cr = rng.uniform(0.45, 0.7)
    stem = _lathe(np.array([[0, 0], [sr * 1.2, 0], [sr, sh * 0.5], [sr * 0.9, sh], [0, sh]]), 32)
    th = np.linspace(0, np.pi / 2, 10)
    arc = np.stack([cr * np.cos(th), cr * 0.7 * np.sin(th)], 1)[1:]
    cap_prof = np.concatenate([[[0, 0], [cr, 0]], arc])
    cap = _lathe(cap_prof, 40)
    cap.apply_translation([0, 0, sh])
    cap_mat = _mat(rng, sym != "none", MODE_SPHERICAL)
    if sym == "none":
        cap_mat = dict(mode=MODE_SPHERICAL, color=np.ones(3), texture=tex_dots(rng))
    return [_Piece(stem, **_solid(rng, np.array([0.92, 0.88, 0.78]))), _Piece(cap, **cap_mat)]


def _hammer(rng, sym):
    L = rng.uniform(1.0, 1.6)
    handle = _cyl(rng.uniform(0.04, 0.07), L, _T(z=L / 2), 20)
    hw = rng.uniform(0.35, 0.6)
    head = _box(hw, 0.12, 0.14, _T(hw * 0.15, 0, L))
    claw = tc.cone(0.07, hw * 0.4, sections=16, transform=_T(-hw * 0.35, 0, L) @ _Ry(-np.pi / 2))
    return [_Piece(handle, **_mat(rng, False, MODE_CYLINDRICAL) if rng.random() < 0.3
                   else _solid(rng)),
            _Piece(head, smooth=False, **_solid(rng, np.full(3, rng.uniform(0.3, 0.7)))),
            _Piece(claw, **_solid(rng, np.full(3, 0.45)))]


def _blob(rng, sym):
    m = tc.icosphere(3)
    v = m.vertices
    disp = np.zeros(len(v))
    for _ in range(4):
        k = rng.normal(size=3) * rng.uniform(1, 3)
        disp += rng.uniform(0.05, 0.2) * np.sin(v @ k + rng.uniform(0, 6.28))
    m = trimesh.Trimesh(v * (1 + disp[:, None]) * rng.uniform(0.6, 1.0, 3), m.faces,
                        process=False)
    return [_Piece(m, **_mat(rng, False, MODE_SPHERICAL))]


def _tree(rng, sym):
    pr = rng.uniform(0.25, 0.35)
    pot = _lathe(np.array([[0, 0], [pr * 0.75, 0], [pr, pr * 1.2], [0, pr * 1.2]]), 32)
    th = rng.uniform(0.3, 0.6)
    trunk = _cyl(0.05, th, _T(z=pr * 1.2 + th / 2), 12)
    pieces = [_Piece(pot, **_solid(rng)), _Piece(trunk, **_solid(rng, np.array([0.4, 0.27, 0.15])))]
    leaf = np.array(colorsys.hsv_to_rgb(rng.uniform(0.2, 0.4), rng.uniform(0.4, 0.8),
                                        rng.uniform(0.35, 0.7)))
    top = pr * 1.2 + th
    for _ in range(int(rng.integers(3, 7))):
        s = tc.icosphere(1, radius=rng.uniform(0.15, 0.3))
        s.apply_translation(rng.normal(size=3) * [0.2, 0.2, 0.15] + [0, 0, top + 0.15])
        pieces.append(_Piece(s, smooth=False, **_solid(rng, leaf * rng.uniform(0.8, 1.2))))
    return pieces


def _book(rng, sym):
    w, h, t = rng.uniform(0.6, 1.0), rng.uniform(0.8, 1.3), rng.uniform(0.1, 0.35)
    cover = _box(w, t, h, _T(z=h / 2))
    pages = _box(w * 0.96, t * 0.85, h * 0.96, _T(0.025 * w, 0, h / 2))
    return [_Piece(cover, smooth=False, **_mat(rng, False, MODE_TRIPLANAR)),
            _Piece(pages, smooth=False, **_solid(rng, np.array([0.95, 0.93, 0.85])))]


def _lshape(rng, sym):
    """Letter-like blocks (L, T, F, step): unions of boxes, painted per block."""
    kind = rng.integers(4)
    a, b, c = rng.uniform(0.2, 0.35), rng.uniform(0.8, 1.4), rng.uniform(0.5, 1.0)
    boxes = [_box(a, a, b, _T(z=b / 2))]
    if kind == 0:  # L
        boxes.append(_box(c, a, a, _T(c / 2, 0, a / 2)))
    elif kind == 1:  # T
        boxes.append(_box(c, a, a, _T(0, 0, b - a / 2)))
    elif kind == 2:  # F
        boxes.append(_box(c, a, a, _T(c / 2, 0, b - a / 2)))
        boxes.append(_box(c * 0.7, a, a, _T(c * 0.35, 0, b * 0.55)))
    else:  # steps
        boxes.append(_box(c, a * 1.5, b * 0.6, _T(c / 2, 0, b * 0.3)))
        boxes.append(_box(c * 0.6, a * 2, b * 0.3, _T(c * 0.3, 0, b * 0.15)))
    return [_Piece(m, smooth=False, **_solid(rng)) for m in boxes]


# category -> (symmetry variants with weights, builder)
CATEGORIES: dict[str, tuple[dict[str, float], Callable]] = {
    "ball": ({"sphere": 0.4, "inf": 0.3, "none": 0.3}, _ball),
    "can": ({"inf": 0.5, "none": 0.5}, _can),
    "box": ({"4": 0.3, "2": 0.3, "none": 0.4}, _box_obj),
    "bottle": ({"inf": 0.4, "none": 0.6}, _bottle),
    "vase": ({"inf": 0.5, "none": 0.5}, _vase),
    "bowl": ({"inf": 0.6, "none": 0.4}, _bowl),
    "pawn": ({"inf": 1.0}, _pawn),
    "traffic_cone": ({"4": 1.0}, _traffic_cone),
    "donut": ({"inf": 0.5, "none": 0.5}, _donut),
    "pill": ({"inf": 1.0}, _pill),
    "ring_stack": ({"inf": 1.0}, _ring_stack),
    "dumbbell": ({"2": 1.0}, _dumbbell),
    "mug": ({"none": 1.0}, _mug),
    "table": ({"4": 0.3, "2": 0.3, "none": 0.4}, _table),
    "chair": ({"none": 1.0}, _chair),
    "lamp": ({"inf": 0.4, "none": 0.6}, _lamp),
    "toy_car": ({"none": 1.0}, _car),
    "house": ({"none": 1.0}, _house),
    "robot": ({"none": 1.0}, _robot),
    "mushroom": ({"inf": 0.4, "none": 0.6}, _mushroom),
    "hammer": ({"none": 1.0}, _hammer),
    "blob": ({"none": 1.0}, _blob),
    "tree": ({"none": 1.0}, _tree),
    "book": ({"none": 1.0}, _book),
    "block_letter": ({"none": 1.0}, _lshape),
}


def variant_symmetry(category: str, seed: int) -> str:
    """The symmetry variant instance `seed` of `category` gets (cheap; no geometry is built)."""
    variants, _ = CATEGORIES[category]
    rng = np.random.default_rng(_seed("variant", category, seed))
    names = list(variants)
    p = np.array([variants[n] for n in names])
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def procedural_spec(category: str, seed: int) -> ObjectSpec:
    """ObjectSpec of one procedural instance."""
    if category not in CATEGORIES:
        raise KeyError(f"unknown procedural category {category!r}")
    return ObjectSpec(name=f"proc/{category}/{seed}", category=category,
                      symmetry=variant_symmetry(category, seed), source="procedural", seed=seed)


def _finish(pieces: list[_Piece], name: str) -> RenderObject:
    """Shade, normalise into the unit sphere (bbox centre at 0), convert to render Parts."""
    meshes = []
    for p in pieces:
        m = p.mesh
        if p.smooth:
            m = trimesh.graph.smooth_shade(m, angle=np.radians(35))
        else:
            m = trimesh.Trimesh(m.vertices[m.faces.reshape(-1)],
                                np.arange(3 * len(m.faces)).reshape(-1, 3), process=False)
        meshes.append(m)
    allv = np.concatenate([m.vertices for m in meshes], 0)
    centre = (allv.min(0) + allv.max(0)) / 2
    scale = 1.0 / np.linalg.norm(allv - centre, axis=1).max()
    parts = []
    for p, m in zip(pieces, meshes, strict=True):
        pos = ((m.vertices - centre) * scale).astype(np.float32)
        if p.smooth:
            nrm = np.asarray(m.vertex_normals, np.float32)
        else:
            nrm = np.repeat(np.asarray(m.face_normals, np.float32), 3, 0)
        colors = None
        if p.color_fn is not None:
            colors = p.color_fn(np.asarray(m.vertices)).astype(np.float32)
        parts.append(Part(pos, nrm, np.asarray(m.faces, np.int32), mode=p.mode,
                          base_color=tuple(float(c) for c in p.color), colors=colors,
                          texture=p.texture, tex_scale=p.tex_scale, specular=p.specular))
    return RenderObject(parts, name)


@functools.lru_cache(maxsize=256)
def build(category: str, seed: int) -> RenderObject:
    """Build instance `seed` of procedural `category` (deterministic, cached)."""
    if category not in CATEGORIES:
        raise KeyError(f"unknown procedural category {category!r}")
    sym = variant_symmetry(category, seed)
    rng = np.random.default_rng(_seed("build", category, seed))
    pieces = CATEGORIES[category][1](rng, sym)
    return _finish(pieces, f"proc/{category}/{seed}")
