"""Rendered multi-view training data with exact ground-truth rotations.

`render_views` renders one sequence of an object: cameras on a turntable-like band or the whole
sphere, looking at the object centre (the world origin), random lights and backgrounds, then the
same crop the inference pipeline applies (square box around the object × U(1.1, 1.2), centre
jitter ±0.07 of the box, resized to S) and camera-like degradations. Rotations are OpenCV
R_cam_from_world of the full-frame camera; the crop is a 2D operation on the image and does not
change them.

`list_objects` splits objects reproducibly (rule in its docstring); `build_cache` writes
`.npz` shards so training never re-renders; `ShardDataset` / `iter_cache` read them back.

CLI: `python -m relpose_cli.synthetic.sequences --out cache/train --split train --sequences 2000`.
"""

from __future__ import annotations

import argparse
import functools
import glob
import json
import math
import os
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.log import logger
from relpose_cli.synthetic.correspondences import sample_depth
from relpose_cli.synthetic.meshes import cache_dir
from relpose_cli.synthetic.objects import list_objects, load_object
from relpose_cli.synthetic.procedural import procedural_spec, random_color
from relpose_cli.synthetic.render import Camera, Lights, Part, RenderObject, get_renderer
from relpose_cli.synthetic.spec import ObjectSpec

PHOTO_DIRS = ("/usr/share/backgrounds", "/usr/share/wallpapers")
FRAME_FACTOR = 2.0  # full render frame side = FRAME_FACTOR * image_size (downsampling = AA)
SHARD_FORMAT = "relpose.synthetic/1"


# ----------------------------------------------------------------------------- cameras


def look_at_np(centre: np.ndarray, up: np.ndarray) -> np.ndarray:
    """R_cam_from_world (3, 3) of an OpenCV camera at `centre` looking at the origin.

    Image -Y (up on screen) is `up` projected onto the image plane.
    """
    z = -centre / np.linalg.norm(centre)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
        if np.linalg.norm(x) < 1e-8:
            x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], 0)


def _roll(R: np.ndarray, angle: float) -> np.ndarray:
    """Rotate the camera about its optical axis by `angle` (radians): Rz(angle) @ R."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R


def _axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def sample_rotations(rng: np.random.Generator, n: int, mode: str = "band") -> np.ndarray:
    """n camera rotations (n, 3, 3) looking at the origin.

    band: up = object +Z tilted by ≤ 10° per sequence, azimuth U(0, 360°), elevation U(-10°, 50°),
    roll U(±15°) (8 % of views U(±60°), 2 % any). sphere: Haar-uniform rotations.
    """
    if mode == "sphere":
        return np.stack([_random_rotation(rng) for _ in range(n)])
    if mode != "band":
        raise RelposeError(f"unknown camera mode {mode!r} (use band or sphere)")
    tilt_axis = np.array([*rng.normal(size=2), 0.0])
    up = _axis_angle(tilt_axis, math.radians(rng.uniform(0, 10))) @ np.array([0, 0, 1.0])
    # orthonormal frame around `up`
    a = np.cross(up, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    out = []
    for _ in range(n):
        az = rng.uniform(0, 2 * math.pi)
        el = math.radians(rng.uniform(-10, 50))
        d = math.cos(el) * (math.cos(az) * a + math.sin(az) * b) + math.sin(el) * up
        R = look_at_np(d, up)
        u = rng.random()
        roll = rng.uniform(-15, 15) if u < 0.9 else rng.uniform(-60, 60) if u < 0.98 \
            else rng.uniform(-180, 180)
        out.append(_roll(R, math.radians(roll)))
    return np.stack(out)


def frame_camera(
    R: np.ndarray, distance: float, frame: int, fill: float, offset: tuple[float, float] = (0, 0)
) -> Camera:
    """Full-frame camera with t = (0, 0, d): the unit sphere projects to radius fill·frame/2.

    `offset` shifts the principal point (in units of the frame size) so the object is off-centre.
    """
    alpha = math.asin(min(1.0 / distance, 0.999))
    f = fill * frame / 2 / math.tan(alpha)
    return Camera(R, np.array([0.0, 0.0, distance]), f, f, frame / 2 + offset[0] * frame,
                  frame / 2 + offset[1] * frame, frame, frame)


# ----------------------------------------------------------------------------- backgrounds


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


# ----------------------------------------------------------------------------- crop, realism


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


# ----------------------------------------------------------------------------- rendering


def render_frame(
    obj: RenderObject, cam: Camera, lights: Lights, bg: np.ndarray, with_depth: bool = False
) -> tuple[np.ndarray, ...]:
    """Render and composite over `bg` -> image (H, W, 3) float32 and alpha (H, W)
    (and with_depth: the camera depth (H, W), inf off the object)."""
    rgb, alpha, *depth = get_renderer().render(obj, cam, lights, with_depth=with_depth)
    # MSAA resolves premultiplied colour (cleared to transparent black): over = rgb + bg (1 - a)
    img = rgb.astype(np.float32) + bg * (1.0 - alpha[..., None])
    return (img, alpha, *depth)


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


def crop_depth(depth: np.ndarray, box: np.ndarray, size: int) -> np.ndarray:
    """The (size, size) depth of the crop `crop_resize` cuts: the frame depth at each crop
    pixel's centre (bilinear on the object, never averaged across its silhouette)."""
    x1, y1, side = pixel_square(box)
    centres = (np.arange(size) + 0.5) * side / size
    uu, vv = np.meshgrid(x1 + centres, y1 + centres)
    pix = np.stack([uu.ravel(), vv.ravel()], 1)
    h, w = depth.shape
    inside = (pix[:, 0] >= 0) & (pix[:, 0] < w) & (pix[:, 1] >= 0) & (pix[:, 1] < h)
    out = np.full(len(pix), np.inf)
    out[inside] = sample_depth(depth, pix[inside])
    return out.reshape(size, size).astype(np.float32)


def crop_camera(cam: Camera, box: np.ndarray, size: int) -> Camera:
    """The camera of a (size, size) crop of `box` of the frame `cam` renders."""
    K = crop_intrinsics(cam.K, box, size)
    return Camera(cam.R, cam.t, K[0, 0], K[1, 1], K[0, 2], K[1, 2], size, size)


def render_views(
    obj: ObjectSpec | RenderObject,
    n_views: int,
    rng: np.random.Generator,
    image_size: int = 160,
    mode: str = "band",
    realism: float = 1.0,
    return_boxes: bool = False,
    return_depth: bool = False,
):
    """Render one sequence of `n_views` crops of `obj`.

    Returns images (V, S, S, 3) uint8 and R_cam_from_world (V, 3, 3) float64 (OpenCV; camera
    centres at distance d from the origin with t = (0, 0, d)). With `return_boxes`, also the
    square crop boxes (V, 4) in full-frame pixels and the full-frame cameras. With
    `return_depth`, last, the crops' depth (V, S, S) float32 (inf off the object) and their own
    cameras (`crop_camera`): what `synthetic.correspondences` needs for dense labels.
    `realism` scales the degradations (0 = clean renders).
    """
    ro = load_object(obj) if isinstance(obj, ObjectSpec) else obj
    frame = int(round(image_size * FRAME_FACTOR))
    Rs = sample_rotations(rng, n_views, mode)
    lights = Lights.random(rng)
    styles = ["plain", "gradient", "noise", "noise"] + (["photo"] * 4 if _photo_paths() else [])
    backdrop = Backdrop(rng, frame, styles[int(rng.integers(len(styles)))])
    shadow = shadow_object(ro, lights.directions[0]) if rng.random() < 0.6 else None
    shadow_k = rng.uniform(0.25, 0.6)
    shadow_blur = frame * rng.uniform(0.01, 0.04)
    base_d = rng.uniform(2.0, 4.5)
    degrade = Degrade(rng, realism)
    images = np.empty((n_views, image_size, image_size, 3), np.uint8)
    depths = np.empty((n_views, image_size, image_size), np.float32) if return_depth else None
    boxes, cams = [], []
    for v in range(n_views):
        d = base_d * rng.uniform(0.9, 1.1)
        cam = frame_camera(Rs[v], d, frame, rng.uniform(0.55, 0.8))
        bg = backdrop.view(Rs[v])
        if shadow is not None and -Rs[v][2, 2] > 0.1:  # camera above the ground plane
            _, sa = get_renderer().render(shadow, cam, lights)
            sa = cv2.GaussianBlur(sa, (0, 0), shadow_blur)
            bg = bg * (1.0 - shadow_k * sa[..., None])
        img, alpha, *depth = render_frame(ro, cam, lights, bg, with_depth=return_depth)
        box = mask_box(alpha)
        if box is None:  # object outside the view: should not happen with look-at cameras
            box = np.array([0, 0, frame, frame], np.float64)
        sq = jitter_box(box, rng)
        crop = crop_resize(img, sq, image_size)
        images[v] = degrade(crop)
        if depths is not None:
            depths[v] = crop_depth(depth[0], sq, image_size)
        boxes.append(sq)
        cams.append(cam)
    out = (images, Rs) + ((np.stack(boxes), cams) if return_boxes else ())
    if return_depth:
        out += (depths, [crop_camera(c, b, image_size) for c, b in zip(cams, boxes, strict=True)])
    return out


# ----------------------------------------------------------------------------- splits


# ----------------------------------------------------------------------------- cache


def _pick(objs: Sequence[ObjectSpec], rng: np.random.Generator, mesh_fraction: float):
    proc = [o for o in objs if o.source == "procedural"]
    mesh = [o for o in objs if o.source != "procedural"]
    if mesh and (not proc or rng.random() < mesh_fraction):
        return mesh[int(rng.integers(len(mesh)))]
    return proc[int(rng.integers(len(proc)))]


def _split_code(split: str) -> int:
    return sum(ord(ch) * 31**i for i, ch in enumerate(split)) % (2**31)


def render_shard(
    path: Path, k: int, objects: Sequence[ObjectSpec], n: int, split: str, views_per_seq: int,
    image_size: int, seed: int, mode_mix: float, mesh_fraction: float, realism: float,
    on_sequence=None, depth: bool = False,
) -> Path:
    """Render shard `k` (n sequences) from an rng seeded by (seed, split, k) and write it."""
    from relpose_cli.io import atomic_path

    rng = np.random.default_rng([seed, _split_code(split), k])
    imgs = np.empty((n, views_per_seq, image_size, image_size, 3), np.uint8)
    rots = np.empty((n, views_per_seq, 3, 3), np.float32)
    extra: dict[str, np.ndarray] = {}
    if depth:
        extra = {"depth": np.empty((n, views_per_seq, image_size, image_size), np.float16),
                 "K": np.empty((n, views_per_seq, 3, 3), np.float32),
                 "t": np.empty((n, views_per_seq, 3), np.float32)}
    names, cats, syms = [], [], []
    for i in range(n):
        obj = _pick(objects, rng, mesh_fraction)
        mode = "sphere" if rng.random() < mode_mix else "band"
        try:
            out = render_views(obj, views_per_seq, rng, image_size, mode, realism,
                               return_depth=depth)
        except Exception as e:  # noqa: BLE001 - one broken mesh must not stop the cache
            logger.warning("render of %s failed (%s); using a procedural box", obj.name, e)
            obj = procedural_spec("box", int(rng.integers(1 << 30)))
            out = render_views(obj, views_per_seq, rng, image_size, mode, realism,
                               return_depth=depth)
        imgs[i], R = out[0], out[1]
        if depth:
            extra["depth"][i] = out[2]
            extra["K"][i] = np.stack([c.K for c in out[3]])
            extra["t"][i] = np.stack([c.t for c in out[3]])
        rots[i] = R
        names.append(obj.name)
        cats.append(obj.category)
        syms.append(obj.symmetry)
        if on_sequence is not None:
            on_sequence()
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, images=imgs, rotations=rots, names=np.array(names),
                                categories=np.array(cats), symmetry=np.array(syms), **extra)
    return path


def build_cache(
    out_dir: str | Path,
    split: str = "train",
    n_sequences: int = 2000,
    views_per_seq: int = 8,
    image_size: int = 160,
    seed: int = 0,
    mode_mix: float = 0.3,
    shard_size: int = 64,
    mesh_fraction: float = 0.5,
    realism: float = 1.0,
    quiet: bool = False,
    objects: Sequence[ObjectSpec] | None = None,
    shards: Sequence[int] | None = None,
    split_seed: int = 0,
    depth: bool = False,
) -> list[Path]:
    """Render `n_sequences` sequences of `split` objects into `.npz` shards in `out_dir`.

    Shard k (`shard_00000.npz`...) holds images (B, V, S, S, 3) uint8, rotations (B, V, 3, 3)
    float32 (R_cam_from_world), names, categories, symmetry (B,) str. It is rendered from an rng
    seeded by (seed, split, k), so the cache is reproducible and finished shards are skipped on
    a rerun (resumable). `mode_mix` is the fraction of sequences with whole-sphere cameras (the
    rest use the band); `mesh_fraction` the share of real-mesh objects when meshes are present.
    `shards` restricts the work to those shard indices (parallel workers); `objects` overrides
    the split's object list, which is otherwise `list_objects(split_seed)[split]`. `depth` also
    stores each crop's depth (B, V, S, S) float16 (inf off the object) and camera (K (B, V, 3, 3),
    t (B, V, 3)), the dense labels of `shard_views`. Returns all shard paths.
    """
    from relpose_cli.cli.common import progress
    from relpose_cli.io import write_text_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if objects is None:
        splits = list_objects(seed=split_seed)
        if split not in splits:
            raise RelposeError(f"unknown split {split!r}; use one of {', '.join(splits)}")
        objects = splits[split]
    if not objects:
        raise RelposeError(f"split {split!r} has no objects")
    n_shards = math.ceil(n_sequences / shard_size)
    paths = [out / f"shard_{k:05d}.npz" for k in range(n_shards)]
    meta = dict(format=SHARD_FORMAT, split=split, sequences=n_sequences, views=views_per_seq,
                image_size=image_size, seed=seed, mode_mix=mode_mix, shard_size=shard_size,
                mesh_fraction=mesh_fraction, realism=realism, split_seed=split_seed, depth=depth)
    write_text_atomic(out / "meta.json", json.dumps(meta, indent=1) + "\n")
    todo = range(n_shards) if shards is None else shards
    t0, done = time.time(), 0
    with progress(quiet) as bar:
        total = sum(min(shard_size, n_sequences - k * shard_size) for k in todo)
        task = bar.add_task(f"render {split}", total=total)
        for k in todo:
            b = min(shard_size, n_sequences - k * shard_size)
            if paths[k].exists():
                bar.advance(task, b)
                continue
            render_shard(paths[k], k, objects, b, split, views_per_seq, image_size, seed,
                         mode_mix, mesh_fraction, realism, lambda: bar.advance(task, 1), depth)
            done += b
    if done:
        dt = time.time() - t0
        logger.info("rendered %d sequences in %.1fs (%.2f seq/s)", done, dt, done / dt)
    return paths


def shard_paths(cache_dir: str | Path) -> list[Path]:
    """Sorted shard files of a cache folder (raises when there are none)."""
    paths = sorted(Path(cache_dir).glob("shard_*.npz"))
    if not paths:
        raise RelposeError(f"no rendered shards (shard_*.npz) in {cache_dir}")
    return paths


def shard_views(path: str | Path, i: int) -> tuple[np.ndarray, list[Camera]]:
    """Depth (V, S, S) float32 and crop cameras of sequence i of a shard written with depth."""
    with np.load(path) as z:
        if "depth" not in z:
            raise RelposeError(f"{path} has no depth: render it with --depth")
        depth, K, t, R = z["depth"][i], z["K"][i], z["t"][i], z["rotations"][i]
    return depth.astype(np.float32), crop_cameras(K, t, R, depth.shape[-1])


def crop_cameras(K: np.ndarray, t: np.ndarray, R: np.ndarray, size: int) -> list[Camera]:
    """The crop cameras of one sequence from a depth shard's K (V, 3, 3), t (V, 3), R (V, 3, 3)."""
    return [Camera(R[v].astype(np.float64), t[v].astype(np.float64), float(K[v, 0, 0]),
                   float(K[v, 1, 1]), float(K[v, 0, 2]), float(K[v, 1, 2]), size, size)
            for v in range(len(K))]


def iter_cache(cache_dir: str | Path) -> Iterator[tuple[np.ndarray, np.ndarray, dict]]:
    """Stream (images (V, S, S, 3) uint8, R (V, 3, 3) float32, info dict) over all shards."""
    for p in shard_paths(cache_dir):
        with np.load(p) as z:
            imgs, rots = z["images"], z["rotations"]
            names, cats, syms = z["names"], z["categories"], z["symmetry"]
        for i in range(len(imgs)):
            yield imgs[i], rots[i], dict(name=str(names[i]), category=str(cats[i]),
                                         symmetry=str(syms[i]))


def _torch_dataset_base():
    try:
        from torch.utils.data import Dataset
    except ImportError:  # pragma: no cover - torch is a dependency
        return object
    return Dataset


class ShardDataset(_torch_dataset_base()):  # type: ignore[misc]
    """Sequences from cache shards: item i -> (images (V, S, S, 3) uint8, R (V, 3, 3) float32).

    Shards are decompressed on first use and kept (all of them by default: 2000 sequences of
    8 views at S = 160 take ~1.2 GB); set `max_cached` to bound memory.
    """

    def __init__(self, cache_dir: str | Path, max_cached: int | None = None) -> None:
        self.paths = shard_paths(cache_dir)
        self.index: list[tuple[int, int]] = []
        self.meta: list[dict] = []
        for k, p in enumerate(self.paths):
            with np.load(p) as z:
                names, cats, syms = z["names"], z["categories"], z["symmetry"]
            for i in range(len(names)):
                self.index.append((k, i))
                self.meta.append(dict(name=str(names[i]), category=str(cats[i]),
                                      symmetry=str(syms[i])))
        self.max_cached = max_cached
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.index)

    def _shard(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k not in self._cache:
            if self.max_cached is not None and len(self._cache) >= self.max_cached:
                self._cache.pop(next(iter(self._cache)))
            with np.load(self.paths[k]) as z:
                self._cache[k] = (z["images"], z["rotations"])
        return self._cache[k]

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        k, j = self.index[i]
        imgs, rots = self._shard(k)
        return imgs[j], rots[j]


# ----------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    """Shell entry: render a cache of training sequences."""
    import logging

    ap = argparse.ArgumentParser(prog="python -m relpose_cli.synthetic.sequences",
                                 description="Render multi-view training sequences into shards.")
    ap.add_argument("--out", required=True, help="output folder for shard_*.npz")
    ap.add_argument("--split", default="train", help="train | val | test | test_categories")
    ap.add_argument("--sequences", type=int, default=2000)
    ap.add_argument("--views", type=int, default=8, help="views per sequence")
    ap.add_argument("--size", type=int, default=160, help="crop size S")
    ap.add_argument("--seed", type=int, default=0, help="render seed")
    ap.add_argument("--split-seed", type=int, default=0, help="seed of the object split")
    ap.add_argument("--sphere", type=float, default=0.3, help="fraction of whole-sphere sequences")
    ap.add_argument("--mesh-fraction", type=float, default=0.5, help="share of real meshes")
    ap.add_argument("--shard-size", type=int, default=64)
    ap.add_argument("--realism", type=float, default=1.0, help="degradation strength (0 = off)")
    ap.add_argument("--workers", type=int, default=1, help="processes (each renders shards)")
    ap.add_argument("--depth", action="store_true",
                    help="also store each view's depth and camera (dense correspondence labels)")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    kw = dict(split=a.split, n_sequences=a.sequences, views_per_seq=a.views,
              image_size=a.size, seed=a.seed, mode_mix=a.sphere, shard_size=a.shard_size,
              mesh_fraction=a.mesh_fraction, realism=a.realism, split_seed=a.split_seed,
              depth=a.depth)
    try:
        if a.workers > 1:
            _parallel(a.out, a.workers, kw)
        else:
            build_cache(a.out, quiet=a.quiet, **kw)
    except RelposeError as e:
        logger.error("error: %s", e)
        return 2
    return 0


def _shard_job(args: tuple) -> None:
    out, kw, shards = args
    build_cache(out, quiet=True, shards=shards, **kw)


def _parallel(out: str, workers: int, kw: dict) -> None:
    """Render shards in `workers` spawned processes (one GL context each), then verify."""
    import multiprocessing as mp

    n_shards = math.ceil(kw["n_sequences"] / kw["shard_size"])
    jobs = [(out, kw, list(range(w, n_shards, workers))) for w in range(workers)]
    with mp.get_context("spawn").Pool(workers) as pool:
        pool.map(_shard_job, jobs)
    build_cache(out, quiet=True, **kw)  # renders anything a worker left undone


if __name__ == "__main__":
    raise SystemExit(main())
