"""Renders along camera paths, frames in path order: what an ordered capture looks like.

A video of an object, or photos taken walking around it, come in the order of the camera's path.
`path_rotations` gives the cameras of four kinds of path about the object's up axis (object +Z
tilted by at most 10° per sequence, as in `sequences.sample_rotations`' band):

- ``arc``: a walk-around arc of U(120°, 240°) at a slowly drifting elevation;
- ``circle``: a full circle (360°, the last frame one step short of the first);
- ``sweep``: back and forth: out by U(90°, 150°), back, and out again (1.5 cycles);
- ``turntable``: the object turns under a fixed camera: one elevation, one roll, a static
  background and the lights fixed to the camera, not to the object.

Hand-held paths (all but the turntable) jitter their step by ±20 %, their elevation and roll by a
few degrees. `render_path` renders one path with the appearance model of
`sequences.render_views` (random lights, backdrop, shadow, crop jitter, degradations), and
`sample_indices` draws N frames of it as the paper samples video frames: evenly spaced
(``uniform``) or a random subset, sorted (``random``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.synthetic.objects import load_object
from relpose_cli.synthetic.render import Lights, RenderObject, get_renderer
from relpose_cli.synthetic.sequences import (
    FRAME_FACTOR,
    Backdrop,
    Degrade,
    _axis_angle,
    _photo_paths,
    _roll,
    crop_resize,
    frame_camera,
    jitter_box,
    look_at_np,
    mask_box,
    render_frame,
    shadow_object,
)
from relpose_cli.synthetic.spec import ObjectSpec

TRAJECTORIES = ("arc", "circle", "sweep", "turntable")
SAMPLINGS = ("uniform", "random")


def _azimuths(kind: str, frames: int, rng: np.random.Generator) -> np.ndarray:
    """Azimuth (radians) of each frame along a path of `kind`, starting at 0."""
    t = np.arange(frames, dtype=np.float64)
    if kind in ("arc", "circle"):
        span = 2 * math.pi if kind == "circle" else math.radians(rng.uniform(120, 240))
        steps = rng.uniform(0.8, 1.2, frames - 1)
        steps *= (span * (frames - 1) / frames if kind == "circle" else span) / steps.sum()
        return np.concatenate([[0.0], np.cumsum(steps)])
    if kind == "sweep":
        amp = math.radians(rng.uniform(90, 150))
        phase = t / (frames - 1) * 3.0  # 1.5 cycles of out-and-back
        tri = np.where(phase % 2 < 1, phase % 2, 2 - phase % 2)
        jitter = rng.normal(0, 0.02, frames) * (phase > 0)
        return amp * (tri + jitter)
    if kind == "turntable":
        return t * (2 * math.pi / frames)
    raise RelposeError(f"unknown trajectory {kind!r}; choose one of {', '.join(TRAJECTORIES)}")


def path_rotations(kind: str, frames: int, rng: np.random.Generator) -> np.ndarray:
    """R_cam_from_world (frames, 3, 3) of a `kind` path, in path order (see the module doc).

    The direction of travel (left or right round the object) and the start azimuth are random.
    """
    az = _azimuths(kind, frames, rng) * (1 if rng.random() < 0.5 else -1)
    az = az + rng.uniform(0, 2 * math.pi)
    tilt_axis = np.array([*rng.normal(size=2), 0.0])
    up = _axis_angle(tilt_axis, math.radians(rng.uniform(0, 10))) @ np.array([0, 0, 1.0])
    a = np.cross(up, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    el0 = rng.uniform(0, 40)
    roll0 = rng.uniform(-10, 10)
    if kind == "turntable":
        el = np.full(frames, el0)
        roll = np.full(frames, roll0)
    else:  # hand-held: slow elevation drift, small roll shake
        drift = np.cumsum(rng.normal(0, 1.5, frames))
        el = np.clip(el0 + drift - drift.mean(), -10, 50)
        roll = roll0 + rng.normal(0, 3, frames)
    out = []
    for f in range(frames):
        e = math.radians(el[f])
        d = math.cos(e) * (math.cos(az[f]) * a + math.sin(az[f]) * b) + math.sin(e) * up
        out.append(_roll(look_at_np(d, up), math.radians(roll[f])))
    return np.stack(out)


def sample_indices(frames: int, n: int, sampling: str, rng: np.random.Generator) -> np.ndarray:
    """n frame indices of a path of `frames`, increasing: evenly spaced or a sorted random draw."""
    if not 2 <= n <= frames:
        raise RelposeError(f"cannot draw {n} of {frames} frames")
    if sampling == "uniform":
        return np.round(np.linspace(0, frames - 1, n)).astype(np.int64)
    if sampling == "random":
        return np.sort(rng.choice(frames, n, replace=False)).astype(np.int64)
    raise RelposeError(f"unknown sampling {sampling!r}; choose one of {', '.join(SAMPLINGS)}")


def _camera_lights(lights: Lights, R0: np.ndarray, R: np.ndarray) -> Lights:
    """`lights` as placed for camera R0, moved with the camera to R (a turntable's room lights:
    fixed to the camera while the object turns)."""
    M = R.T @ R0
    return Lights(lights.directions @ M.T, lights.colors, lights.ambient)


def render_path(
    obj: ObjectSpec | RenderObject,
    kind: str,
    frames: int,
    rng: np.random.Generator,
    image_size: int = 160,
    realism: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Render a `kind` path of `frames` crops of `obj`, in path order.

    Returns images (F, S, S, 3) uint8 and R_cam_from_world (F, 3, 3) float64 (OpenCV), rendered
    and cropped as `sequences.render_views` does.
    """
    ro = load_object(obj) if isinstance(obj, ObjectSpec) else obj
    frame = int(round(image_size * FRAME_FACTOR))
    Rs = path_rotations(kind, frames, rng)
    lights = Lights.random(rng)
    styles = ["plain", "gradient", "noise", "noise"] + (["photo"] * 4 if _photo_paths() else [])
    backdrop = Backdrop(rng, frame, styles[int(rng.integers(len(styles)))])
    turntable = kind == "turntable"
    shadow = shadow_object(ro, lights.directions[0]) if rng.random() < 0.6 and not turntable \
        else None
    shadow_k = rng.uniform(0.25, 0.6)
    shadow_blur = frame * rng.uniform(0.01, 0.04)
    base_d = rng.uniform(2.0, 4.5)
    fill = rng.uniform(0.55, 0.8)
    degrade = Degrade(rng, realism)
    still = backdrop.view(Rs[0])
    images = np.empty((frames, image_size, image_size, 3), np.uint8)
    for v in range(frames):
        if turntable:  # fixed camera and room: one distance, background and lighting
            cam = frame_camera(Rs[v], base_d, frame, fill)
            bg, lit = still, _camera_lights(lights, Rs[0], Rs[v])
        else:
            cam = frame_camera(Rs[v], base_d * rng.uniform(0.95, 1.05), frame,
                               fill * rng.uniform(0.95, 1.05))
            bg, lit = backdrop.view(Rs[v]), lights
        if shadow is not None and -Rs[v][2, 2] > 0.1:
            _, sa = get_renderer().render(shadow, cam, lights)
            sa = cv2.GaussianBlur(sa, (0, 0), shadow_blur)
            bg = bg * (1.0 - shadow_k * sa[..., None])
        img, alpha = render_frame(ro, cam, lit, bg)
        box = mask_box(alpha)
        if box is None:
            box = np.array([0, 0, frame, frame], np.float64)
        images[v] = degrade(crop_resize(img, jitter_box(box, rng), image_size))
    return images, Rs
