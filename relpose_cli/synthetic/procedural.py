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

import numpy as np
import trimesh
import trimesh.creation as tc

from relpose_cli.synthetic.primitives import (
    Piece,
    at,
    cuboid,
    cyl,
    lathe,
    material,
    rx,
    ry,
    solid,
)
from relpose_cli.synthetic.render import (
    MODE_CYLINDRICAL,
    MODE_SPHERICAL,
    MODE_TRIPLANAR,
    Part,
    RenderObject,
)
from relpose_cli.synthetic.spec import ObjectSpec
from relpose_cli.synthetic.textures import random_color, tex_dots, tex_rings, tex_wood


def _seed(*keys: object) -> int:
    """A stable 63-bit seed from any keys (independent of PYTHONHASHSEED)."""
    h = hashlib.sha256("/".join(map(str, keys)).encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


# ----------------------------------------------------------------------------- categories


def _ball(rng, sym):
    m = tc.icosphere(subdivisions=3)
    if sym == "sphere":
        return [Piece(m, **solid(rng))]
    if sym == "inf":
        return [Piece(m, mode=MODE_CYLINDRICAL, color=np.ones(3), texture=tex_rings(rng))]
    return [Piece(m, **material(rng, False, MODE_SPHERICAL))]


def _can(rng, sym):
    r, h = rng.uniform(0.3, 0.6), rng.uniform(0.6, 1.6)
    return [Piece(cyl(r, h), **material(rng, sym != "none", MODE_CYLINDRICAL))]


def _box_obj(rng, sym):
    if sym == "4":
        s = rng.uniform(0.5, 1.2)
        dims = (s, s, rng.choice([s, rng.uniform(0.3, 1.5)]))
    else:
        dims = tuple(np.sort(rng.uniform(0.25, 1.5, 3))[rng.permutation(3)])
        if abs(dims[0] - dims[1]) < 0.1:
            dims = (dims[0], dims[1] + 0.2, dims[2])
    m = cuboid(*dims)
    if sym == "none":
        return [Piece(m, smooth=False, **material(rng, False, MODE_TRIPLANAR))]
    return [Piece(m, smooth=False, **solid(rng))]


def _bottle(rng, sym):
    r = rng.uniform(0.25, 0.45)
    hb = rng.uniform(0.8, 1.4)
    rn = r * rng.uniform(0.25, 0.45)
    hs = rng.uniform(0.15, 0.4)
    hn = rng.uniform(0.15, 0.4)
    prof = [[0, 0], [r * 0.95, 0], [r, 0.03], [r, hb], [rn, hb + hs], [rn, hb + hs + hn],
            [0, hb + hs + hn]]
    body = lathe(np.array(prof))
    cap = cyl(rn * 1.15, 0.12, at(z=hb + hs + hn + 0.04), sections=24)
    pieces = [Piece(body, **material(rng, sym != "none", MODE_CYLINDRICAL)),
              Piece(cap, **solid(rng))]
    return pieces


def _vase(rng, sym):
    h = rng.uniform(1.0, 2.0)
    zs = np.linspace(0, h, 14)
    a, f, ph = rng.uniform(0.05, 0.2), rng.uniform(0.5, 2.0), rng.uniform(0, 6.28)
    rad = rng.uniform(0.3, 0.5) + a * np.sin(zs / h * f * np.pi * 2 + ph)
    prof = np.concatenate([[[0, 0]], np.stack([rad, zs], 1), [[0, h]]])
    return [Piece(lathe(prof), **material(rng, sym != "none", MODE_CYLINDRICAL))]


def _bowl(rng, sym):
    r = rng.uniform(0.6, 1.0)
    d = rng.uniform(0.35, 0.6)
    th = np.linspace(0, np.pi / 2, 10)
    outer = np.stack([r * np.sin(th) + 0.001, d - d * np.cos(th)], 1)
    ti = th[::-1]
    inner = np.stack([(r - 0.05) * np.sin(ti) + 0.001, d + 0.05 - d * np.cos(ti)], 1)
    prof = np.concatenate([[[0, 0]], outer[1:], [[r, d + 0.05]], inner, [[0, 0.05]]])
    return [Piece(lathe(prof), **material(rng, sym != "none", MODE_CYLINDRICAL))]


def _pawn(rng, sym):
    r = rng.uniform(0.35, 0.5)
    prof = [[0, 0], [r, 0], [r, 0.12], [r * 0.7, 0.2], [r * 0.35, 0.7], [r * 0.6, 0.78],
            [r * 0.3, 0.86], [0, 0.86]]
    body = lathe(np.array(prof))
    head = tc.icosphere(2, radius=r * 0.55)
    head.apply_translation([0, 0, 0.86 + r * 0.45])
    m = solid(rng)
    return [Piece(body, **m), Piece(head, **m)]


def _traffic_cone(rng, sym):
    h = rng.uniform(1.0, 1.6)
    r = rng.uniform(0.25, 0.4)
    cone = tc.cone(r, h, sections=40, transform=at(z=0.05))
    base = cuboid(r * 2.6, r * 2.6, 0.1, at(z=0.0))
    mat = dict(mode=MODE_CYLINDRICAL, color=np.ones(3), texture=tex_rings(rng))
    if rng.random() < 0.4:
        mat = solid(rng)
    return [Piece(cone, **mat), Piece(base, smooth=False, **solid(rng))]


def _donut(rng, sym):
    R, r = rng.uniform(0.6, 0.8), rng.uniform(0.2, 0.35)
    m = tc.torus(R, r, major_sections=48, minor_sections=24)
    if sym == "inf":
        return [Piece(m, **solid(rng))]
    return [Piece(m, **material(rng, False, MODE_SPHERICAL))]


def _pill(rng, sym):
    r, h = rng.uniform(0.2, 0.4), rng.uniform(0.6, 1.4)
    m = tc.capsule(height=h, radius=r, count=[24, 24])
    a, b = random_color(rng), random_color(rng)

    def fn(p: np.ndarray) -> np.ndarray:
        return np.where((p[:, 2:3] > 0), a, b)

    return [Piece(m, color=np.ones(3), color_fn=fn, specular=0.4)]


def _ring_stack(rng, sym):
    n = int(rng.integers(3, 7))
    pieces, z = [], 0.0
    for k in range(n):
        rr = 0.6 * (1 - 0.12 * k) * rng.uniform(0.9, 1.05)
        hh = rng.uniform(0.12, 0.2)
        ring = tc.torus(rr - hh / 2, hh / 2, transform=at(z=z + hh / 2), major_sections=40,
                        minor_sections=12)
        pieces.append(Piece(ring, **solid(rng)))
        z += hh
    pieces.append(Piece(cyl(0.08, z + 0.2, at(z=(z + 0.2) / 2)), **solid(rng)))
    pieces.append(Piece(cyl(0.7, 0.08, at(z=-0.04)), **solid(rng)))
    return pieces


def _dumbbell(rng, sym):
    L = rng.uniform(0.8, 1.4)
    rw = rng.uniform(0.2, 0.4)
    ww = rng.uniform(0.12, 0.3)
    bar = cyl(0.06, L + 2 * ww, ry(np.pi / 2))
    wm = solid(rng)
    pieces = [Piece(bar, **solid(rng))]
    for s in (-1, 1):
        pieces.append(Piece(cyl(rw, ww, at(x=s * (L / 2)) @ ry(np.pi / 2)), **wm))
    return pieces


def _mug(rng, sym):
    r, h = rng.uniform(0.35, 0.5), rng.uniform(0.6, 1.0)
    wall = tc.annulus(r - 0.04, r, h, sections=48, transform=at(z=h / 2))
    bottom = cyl(r - 0.02, 0.05, at(z=0.025))
    hr = h * rng.uniform(0.25, 0.35)
    handle = tc.torus(hr, 0.04, major_sections=32, minor_sections=12,
                      transform=at(x=r, z=h / 2) @ rx(np.pi / 2))
    body = material(rng, rng.random() < 0.5, MODE_CYLINDRICAL)
    return [Piece(wall, **body), Piece(bottom, **body), Piece(handle, **solid(
        rng, body["color"] if body.get("texture") is None else None))]


def _table(rng, sym):
    w = rng.uniform(0.8, 1.4)
    d = w if sym == "4" else w * rng.uniform(0.5, 0.8)
    h = rng.uniform(0.6, 1.0)
    top_t = rng.uniform(0.04, 0.1)
    wood = rng.random() < 0.5
    top_mat = dict(mode=MODE_TRIPLANAR, color=np.ones(3), texture=tex_wood(rng)) if wood \
        else solid(rng)
    leg_mat = solid(rng)
    pieces = [Piece(cuboid(w, d, top_t, at(z=h - top_t / 2)), smooth=False, **top_mat)]
    lr = rng.uniform(0.025, 0.06)
    round_legs = rng.random() < 0.5
    for sx in (-1, 1):
        for sy in (-1, 1):
            T = at(sx * (w / 2 - 2 * lr), sy * (d / 2 - 2 * lr), (h - top_t) / 2)
            leg = cyl(lr, h - top_t, T, 16) if round_legs else cuboid(2 * lr, 2 * lr, h - top_t, T)
            pieces.append(Piece(leg, smooth=round_legs, **leg_mat))
    if sym == "none":
        pieces.append(Piece(cuboid(w * 0.4, 0.02, h * 0.12, at(0, -d / 2, h - top_t - h * 0.07)),
                             smooth=False, **solid(rng)))
    return pieces


def _chair(rng, sym):
    w, h = rng.uniform(0.6, 0.9), rng.uniform(0.5, 0.7)
    hb = rng.uniform(0.4, 0.8)
    mat = dict(mode=MODE_TRIPLANAR, color=np.ones(3), texture=tex_wood(rng)) \
        if rng.random() < 0.5 else solid(rng)
    seat = solid(rng) if rng.random() < 0.5 else mat
    pieces = [Piece(cuboid(w, w, 0.06, at(z=h)), smooth=False, **seat)]
    lr = 0.03
    for sx in (-1, 1):
        for sy in (-1, 1):
            pieces.append(Piece(cuboid(2 * lr, 2 * lr, h, at(sx * (w / 2 - lr), sy * (w / 2 - lr),
                                                            h / 2)), smooth=False, **mat))
    pieces.append(Piece(cuboid(w, 0.05, hb, at(0, w / 2 - 0.025, h + hb / 2)), smooth=False, **mat))
    return pieces


def _lamp(rng, sym):
    base_r = rng.uniform(0.25, 0.4)
    ph = rng.uniform(0.8, 1.4)
    metal = solid(rng)
    pieces = [Piece(cyl(base_r, 0.06, at(z=0.03)), **metal),
              Piece(cyl(0.03, ph, at(z=ph / 2), 16), **metal)]
    shade_h = rng.uniform(0.3, 0.5)
    if sym == "none":
        arm = rng.uniform(0.2, 0.45)
        pieces.append(Piece(cyl(0.025, arm, at(x=arm / 2, z=ph) @ ry(np.pi / 2), 16), **metal))
        shade = tc.cone(rng.uniform(0.18, 0.3), shade_h, sections=32,
                        transform=at(x=arm, z=ph + 0.05) @ rx(np.pi))
    else:
        prof = [[0.12, 0], [0.35, -shade_h], [0.36, -shade_h], [0.13, 0.0]]
        shade = lathe(np.array(prof) * rng.uniform(0.9, 1.2))
        shade.apply_translation([0, 0, ph + shade_h * 0.8])
    pieces.append(Piece(shade, **solid(rng)))
    return pieces


def _car(rng, sym):
    L, W, H = rng.uniform(1.2, 1.8), rng.uniform(0.6, 0.8), rng.uniform(0.25, 0.4)
    wr = rng.uniform(0.14, 0.2)
    body_mat = solid(rng, random_color(rng, (0.6, 1.0)))
    pieces = [Piece(cuboid(L, W, H, at(z=wr + H / 2)), smooth=False, **body_mat)]
    cl = L * rng.uniform(0.4, 0.6)
    cx = rng.uniform(-0.2, 0.05) * L
    pieces.append(Piece(cuboid(cl, W * 0.9, H * 0.8, at(cx, 0, wr + H + H * 0.4)), smooth=False,
                         **solid(rng, np.array([0.25, 0.3, 0.38]) * rng.uniform(0.6, 1.4))))
    tyre = solid(rng, np.full(3, 0.12))
    for sx in (-1, 1):
        for sy in (-1, 1):
            T = at(sx * L * 0.32, sy * W / 2, wr) @ rx(np.pi / 2)
            pieces.append(Piece(cyl(wr, 0.12, T, 20), **tyre))
    for sy in (-1, 1):
        pieces.append(Piece(cuboid(0.03, 0.12, 0.06, at(L / 2, sy * W * 0.32, wr + H * 0.6)),
                             smooth=False, **solid(rng, np.array([1.0, 0.95, 0.6]))))
    return pieces


def _house(rng, sym):
    w, d, h = rng.uniform(0.8, 1.3), rng.uniform(0.7, 1.1), rng.uniform(0.6, 1.0)
    rh = rng.uniform(0.3, 0.6)
    walls = cuboid(w, d, h, at(z=h / 2))
    # triangular prism roof: ridge along x
    v = np.array([[-w / 2 - 0.05, -d / 2 - 0.08, h], [w / 2 + 0.05, -d / 2 - 0.08, h],
                  [w / 2 + 0.05, d / 2 + 0.08, h], [-w / 2 - 0.05, d / 2 + 0.08, h],
                  [-w / 2 - 0.05, 0, h + rh], [w / 2 + 0.05, 0, h + rh]])
    f = np.array([[0, 1, 5], [0, 5, 4], [2, 3, 4], [2, 4, 5], [0, 4, 3], [1, 2, 5],
                  [0, 3, 2], [0, 2, 1]])
    roof = trimesh.Trimesh(v, f, process=False)
    pieces = [Piece(walls, smooth=False, **solid(rng)),
              Piece(roof, smooth=False, **solid(rng))]
    dx = rng.uniform(-0.25, 0.25) * w
    pieces.append(Piece(cuboid(0.22, 0.03, 0.4, at(dx, -d / 2, 0.2)), smooth=False,
                         **solid(rng)))
    win = solid(rng, np.array([0.6, 0.75, 0.9]))
    for _ in range(int(rng.integers(1, 4))):
        side = rng.integers(3)
        z = rng.uniform(0.45, 0.75) * h
        if side == 0:
            T = at(rng.uniform(-0.35, 0.35) * w, d / 2, z)
            m = cuboid(0.18, 0.03, 0.18, T)
        else:
            T = at((1 if side == 1 else -1) * w / 2, rng.uniform(-0.3, 0.3) * d, z)
            m = cuboid(0.03, 0.18, 0.18, T)
        pieces.append(Piece(m, smooth=False, **win))
    return pieces


def _robot(rng, sym):
    bw, bh = rng.uniform(0.5, 0.8), rng.uniform(0.6, 1.0)
    legs_h = rng.uniform(0.3, 0.5)
    mat, mat2 = solid(rng), solid(rng)
    pieces = [Piece(cuboid(bw, bw * 0.6, bh, at(z=legs_h + bh / 2)), smooth=False, **mat)]
    hs = bw * rng.uniform(0.45, 0.7)
    hz = legs_h + bh + hs / 2 + 0.03
    pieces.append(Piece(cuboid(hs, hs, hs, at(z=hz)), smooth=False, **mat2))
    eye = solid(rng, np.array([0.95, 0.9, 0.2]))
    for sx in (-1, 1):
        e = tc.icosphere(1, radius=hs * 0.12)
        e.apply_translation([sx * hs * 0.22, -hs / 2, hz + hs * 0.1])
        pieces.append(Piece(e, **eye))
        pieces.append(Piece(cuboid(0.12, 0.12, legs_h, at(sx * bw * 0.25, 0, legs_h / 2)),
                             smooth=False, **mat2))
        arm_a = rng.uniform(-0.6, 0.6)
        T = at(sx * (bw / 2 + 0.06), 0, legs_h + bh * 0.75) @ ry(arm_a) @ at(z=-bh * 0.3)
        pieces.append(Piece(cuboid(0.1, 0.1, bh * 0.6, T), smooth=False, **mat2))
    return pieces


def _mushroom(rng, sym):
    sh = rng.uniform(0.5, 0.9)
    sr = rng.uniform(0.12, 0.22)
    cr = rng.uniform(0.45, 0.7)
    stem = lathe(np.array([[0, 0], [sr * 1.2, 0], [sr, sh * 0.5], [sr * 0.9, sh], [0, sh]]), 32)
    th = np.linspace(0, np.pi / 2, 10)
    arc = np.stack([cr * np.cos(th), cr * 0.7 * np.sin(th)], 1)[1:]
    cap_prof = np.concatenate([[[0, 0], [cr, 0]], arc])
    cap = lathe(cap_prof, 40)
    cap.apply_translation([0, 0, sh])
    cap_mat = material(rng, sym != "none", MODE_SPHERICAL)
    if sym == "none":
        cap_mat = dict(mode=MODE_SPHERICAL, color=np.ones(3), texture=tex_dots(rng))
    return [Piece(stem, **solid(rng, np.array([0.92, 0.88, 0.78]))), Piece(cap, **cap_mat)]


def _hammer(rng, sym):
    L = rng.uniform(1.0, 1.6)
    handle = cyl(rng.uniform(0.04, 0.07), L, at(z=L / 2), 20)
    hw = rng.uniform(0.35, 0.6)
    head = cuboid(hw, 0.12, 0.14, at(hw * 0.15, 0, L))
    claw = tc.cone(0.07, hw * 0.4, sections=16, transform=at(-hw * 0.35, 0, L) @ ry(-np.pi / 2))
    return [Piece(handle, **material(rng, False, MODE_CYLINDRICAL) if rng.random() < 0.3
                   else solid(rng)),
            Piece(head, smooth=False, **solid(rng, np.full(3, rng.uniform(0.3, 0.7)))),
            Piece(claw, **solid(rng, np.full(3, 0.45)))]


def _blob(rng, sym):
    m = tc.icosphere(3)
    v = m.vertices
    disp = np.zeros(len(v))
    for _ in range(4):
        k = rng.normal(size=3) * rng.uniform(1, 3)
        disp += rng.uniform(0.05, 0.2) * np.sin(v @ k + rng.uniform(0, 6.28))
    m = trimesh.Trimesh(v * (1 + disp[:, None]) * rng.uniform(0.6, 1.0, 3), m.faces,
                        process=False)
    return [Piece(m, **material(rng, False, MODE_SPHERICAL))]


def _tree(rng, sym):
    pr = rng.uniform(0.25, 0.35)
    pot = lathe(np.array([[0, 0], [pr * 0.75, 0], [pr, pr * 1.2], [0, pr * 1.2]]), 32)
    th = rng.uniform(0.3, 0.6)
    trunk = cyl(0.05, th, at(z=pr * 1.2 + th / 2), 12)
    pieces = [Piece(pot, **solid(rng)), Piece(trunk, **solid(rng, np.array([0.4, 0.27, 0.15])))]
    leaf = np.array(colorsys.hsv_to_rgb(rng.uniform(0.2, 0.4), rng.uniform(0.4, 0.8),
                                        rng.uniform(0.35, 0.7)))
    top = pr * 1.2 + th
    for _ in range(int(rng.integers(3, 7))):
        s = tc.icosphere(1, radius=rng.uniform(0.15, 0.3))
        s.apply_translation(rng.normal(size=3) * [0.2, 0.2, 0.15] + [0, 0, top + 0.15])
        pieces.append(Piece(s, smooth=False, **solid(rng, leaf * rng.uniform(0.8, 1.2))))
    return pieces


def _book(rng, sym):
    w, h, t = rng.uniform(0.6, 1.0), rng.uniform(0.8, 1.3), rng.uniform(0.1, 0.35)
    cover = cuboid(w, t, h, at(z=h / 2))
    pages = cuboid(w * 0.96, t * 0.85, h * 0.96, at(0.025 * w, 0, h / 2))
    return [Piece(cover, smooth=False, **material(rng, False, MODE_TRIPLANAR)),
            Piece(pages, smooth=False, **solid(rng, np.array([0.95, 0.93, 0.85])))]


def _lshape(rng, sym):
    """Letter-like blocks (L, T, F, step): unions of boxes, painted per block."""
    kind = rng.integers(4)
    a, b, c = rng.uniform(0.2, 0.35), rng.uniform(0.8, 1.4), rng.uniform(0.5, 1.0)
    boxes = [cuboid(a, a, b, at(z=b / 2))]
    if kind == 0:  # L
        boxes.append(cuboid(c, a, a, at(c / 2, 0, a / 2)))
    elif kind == 1:  # T
        boxes.append(cuboid(c, a, a, at(0, 0, b - a / 2)))
    elif kind == 2:  # F
        boxes.append(cuboid(c, a, a, at(c / 2, 0, b - a / 2)))
        boxes.append(cuboid(c * 0.7, a, a, at(c * 0.35, 0, b * 0.55)))
    else:  # steps
        boxes.append(cuboid(c, a * 1.5, b * 0.6, at(c / 2, 0, b * 0.3)))
        boxes.append(cuboid(c * 0.6, a * 2, b * 0.3, at(c * 0.3, 0, b * 0.15)))
    return [Piece(m, smooth=False, **solid(rng)) for m in boxes]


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


def _finish(pieces: list[Piece], name: str) -> RenderObject:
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
