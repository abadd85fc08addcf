"""Rendered captures for the battery (`battery.py render`): held-out textured meshes shot as
people shoot objects, with exact cameras.

- walk-around: the person walks around the object, which stands on a textured floor inside a
  textured room, so the backdrop moves with the world (540x960 portrait like a phone held
  upright, and 1000x750);
- turntable: the object turns in front of a still textured backdrop, which the camera does
  not see move; only its masks keep the features on the object.

Each capture: OUT/<name>/images/NNN.png, masks/NNN.png (the object's coverage) and
cameras_gt.json (DESIGN.md format). One focal length per capture, the elevation drifting
between 10 and 35 degrees, a hand's roll of a few degrees and distance changes of +-8 %.
Needs the meshes in ../shared/meshes (read, never copied).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from common import CONVENTION  # noqa: E402
from PIL import Image

# name: (kind, width, height, held-out mesh index, views: None for --views)
CAPTURES = {
    "walk540-a": ("walk", 540, 960, 0, None),
    "walk540-b": ("walk", 540, 960, 8, None),
    "walk1000-c": ("walk", 1000, 750, 16, None),
    "turntable540-d": ("turntable", 540, 960, 24, None),
    "walk540-e": ("walk", 540, 960, 32, 100),  # 100 photos: solve_end_to_end's memory
    "walk540-f": ("walk", 540, 960, 40, 200),  # 200 photos: N = 100 draws that differ
}


def _tiles(rng: np.random.Generator, rows: int, cols: int) -> np.ndarray:
    """A rows x cols grid of distinct 128-px product labels (`textures.tex_label`)."""
    from relpose_cli.synthetic.textures import tex_label

    return np.concatenate([np.concatenate([tex_label(rng, 128) for _ in range(cols)], 1)
                           for _ in range(rows)], 0)


def _room(rng: np.random.Generator, z0: float):
    """The textured room's parts: a cylinder wall of radius 5 and a floor at height z0, each
    covered once by its own labels (no repeated texture for the matcher to confuse)."""
    from relpose_cli.synthetic.render import MODE_UV, Part

    sections, radius, height = 192, 5.0, 6.0
    a = np.linspace(0, 2 * np.pi, sections + 1)  # the seam's column twice, so uv does not wrap
    ring = np.c_[radius * np.cos(a), radius * np.sin(a)]
    pos = np.concatenate([np.c_[ring, np.full(len(a), z0)],
                          np.c_[ring, np.full(len(a), z0 + height)]])
    normals = -np.c_[np.cos(a), np.sin(a), np.zeros(len(a))]
    uv = np.concatenate([np.c_[a / (2 * np.pi), np.zeros(len(a))],
                         np.c_[a / (2 * np.pi), np.ones(len(a))]])
    k = np.arange(sections)
    top = k + len(a)
    faces = np.concatenate([np.c_[k, k + 1, top + 1], np.c_[k, top + 1, top]])
    wall = Part(pos.astype(np.float32), np.concatenate([normals, normals]).astype(np.float32),
                faces.astype(np.int32), mode=MODE_UV, base_color=(1, 1, 1),
                uv=uv.astype(np.float32), texture=_tiles(rng, 4, 24), specular=0.05)
    corners = np.array([[-5.5, -5.5], [5.5, -5.5], [5.5, 5.5], [-5.5, 5.5]], np.float32)
    floor = Part(np.c_[corners, np.full(4, z0 - 0.001, np.float32)],
                 np.tile(np.float32([0, 0, 1]), (4, 1)), np.array([[0, 1, 2], [0, 2, 3]], np.int32),
                 mode=MODE_UV, base_color=(1, 1, 1), uv=(corners + 5.5) / 11.0,
                 texture=_tiles(rng, 8, 8), specular=0.05)
    return [wall, floor]


def render_capture(out: Path, kind: str, width: int, height: int, index: int,
                   views: int) -> None:
    """One capture of held-out mesh `index` (see the module docstring) into out."""
    from relpose_cli.synthetic.objects import list_objects, load_object
    from relpose_cli.synthetic.render import Camera, Lights, RenderObject, get_renderer
    from relpose_cli.synthetic.viewpoints import _roll, look_at_np

    meshes = [o for o in list_objects()["test"] if o.source != "procedural"]
    spec = meshes[index % len(meshes)]
    rng = np.random.default_rng(index)
    obj = load_object(spec)
    z0 = float(obj.vertices()[:, 2].min())
    scene = RenderObject(obj.parts + _room(rng, z0), obj.name + "#room")
    lights = Lights(np.array([[0.3, 0.2, 0.93], [-0.5, 0.4, 0.6]]),
                    np.array([[0.7, 0.7, 0.7], [0.3, 0.3, 0.3]]), np.full(3, 0.4))
    still = _tiles(rng, 4, 4)  # the turntable's still backdrop: a printed poster behind it
    still = np.asarray(Image.fromarray(still).resize((width, height)), np.float32)
    focal = 0.8 * max(width, height)
    renderer = get_renderer()
    start, distance = rng.uniform(0, 2 * math.pi), 3.0
    frames = []
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(exist_ok=True)
    for v in range(views):
        az = start + 2 * math.pi * v / views
        el = math.radians(22.5 + 12.5 * math.sin(2 * math.pi * v / views * 2 + index))
        d = distance * rng.uniform(0.92, 1.08)
        C = d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                          math.sin(el)])
        R = _roll(look_at_np(C, np.array([0.0, 0.0, 1.0])), math.radians(rng.uniform(-4, 4)))
        t = -R @ C
        cam = Camera(R, t, focal, focal, width / 2, height / 2, width, height)
        rgb_obj, alpha = renderer.render(obj, cam, lights)
        if kind == "walk":
            rgb, _ = renderer.render(scene, cam, lights)
            img = rgb.astype(np.float32)
        else:
            img = rgb_obj.astype(np.float32) + still * (1.0 - alpha[..., None])
        img = img + rng.normal(0, 2.0, img.shape)  # sensor noise
        name = f"{v:03d}.png"
        Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(out / "images" / name)
        Image.fromarray((alpha > 0.5).astype(np.uint8) * 255).save(out / "masks" / name)
        frames.append({"file": f"images/{name}", "width": width, "height": height,
                       "K": cam.K.tolist(), "R": R.tolist(), "t": t.tolist()})
    (out / "cameras_gt.json").write_text(json.dumps({"convention": CONVENTION,
                                                     "frames": frames}))
    print(f"{out.name}: {spec.name}, {views} views of {width}x{height} ({kind})", flush=True)


def render_all(root: Path, views: int) -> None:
    """Every capture of CAPTURES under root (captures already there are kept)."""
    import torch

    torch.set_num_threads(1)
    for name, (kind, w, h, index, count) in CAPTURES.items():
        if not (root / name / "cameras_gt.json").is_file():
            render_capture(root / name, kind, w, h, index, count or views)
