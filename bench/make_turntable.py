"""Render a photo folder for the benches: a photo walk around one validation (or test) mesh.

Writes OUT/images/NN.png (full frames), OUT/bboxes.json and OUT/cameras_gt.json (DESIGN.md
format), the layout `relpose solve` reads. `--every K` keeps every K-th view, so a 5-image set is
a subset of the 20-image one. Needs the meshes in ../shared/meshes (read, never copied).

    python bench/make_turntable.py /tmp/turntable20 --views 20
    python bench/make_turntable.py /tmp/turntable5 --views 20 --every 4
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from relpose_cli.synthetic.objects import list_objects


def turntable(obj, n_views: int, rng: np.random.Generator, frame: int, realism: float,
              one_lens: bool = False):
    """Full frames (V, F, F, 3) uint8, square object boxes (V, 4), K (V, 3, 3), R (V, 3, 3).

    Cameras orbit the object's +Z axis at one elevation (U(5°, 40°)) with evenly spaced azimuths
    (random start) and mild roll, like a photo walk around an object on a table. Each view draws
    its own zoom (the object filling 55-80 % of the frame) unless `one_lens`: then every view
    keeps the first view's focal length, as one camera would, and only the ±5 % distance
    changes the object's size (the random draws are the same, so the views match otherwise).
    """
    from relpose_cli.synthetic.objects import load_object
    from relpose_cli.synthetic.procedural import random_color
    from relpose_cli.synthetic.render import Camera, Lights
    from relpose_cli.synthetic.sequences import (
        Degrade,
        _roll,
        background,
        frame_camera,
        jitter_box,
        look_at_np,
        mask_box,
        render_frame,
    )

    ro = load_object(obj)
    lights = Lights.random(rng)
    style = ["plain", "gradient", "noise"][int(rng.integers(3))]
    base = random_color(rng, (0.0, 0.5)) * 255
    degrade = Degrade(rng, realism)
    distance = rng.uniform(2.0, 4.0)
    elevation = math.radians(rng.uniform(5, 40))
    start = rng.uniform(0, 2 * math.pi)
    up = np.array([0.0, 0.0, 1.0])
    frames, boxes, Ks, Rs = [], [], [], []
    for v in range(n_views):
        az = start + 2 * math.pi * v / n_views
        d = np.array([math.cos(elevation) * math.cos(az), math.cos(elevation) * math.sin(az),
                      math.sin(elevation)])  # fmt: skip
        R = _roll(look_at_np(d, up), math.radians(rng.uniform(-5, 5)))
        cam = frame_camera(R, distance * rng.uniform(0.95, 1.05), frame, rng.uniform(0.55, 0.8))
        if one_lens and Ks:
            f = Ks[0][0, 0]
            cam = Camera(R, cam.t, f, f, cam.cx, cam.cy, frame, frame)
        img, alpha = render_frame(ro, cam, lights, background(rng, frame, style, base))
        box = mask_box(alpha)
        if box is None:
            box = np.array([0, 0, frame, frame], np.float64)
        frames.append(degrade(img))
        boxes.append(jitter_box(box, rng))
        Ks.append(cam.K)
        Rs.append(R)
    return np.stack(frames), np.stack(boxes), np.stack(Ks), np.stack(Rs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--views", type=int, default=20, help="views rendered around the object")
    ap.add_argument("--every", type=int, default=1, help="keep every K-th view")
    ap.add_argument("--frame", type=int, default=512, help="frame size in pixels")
    ap.add_argument("--object", type=int, default=0, help="index among the split's meshes")
    ap.add_argument("--split", choices=("val", "test"), default="val")
    ap.add_argument("--lens", choices=("per-view", "one"), default="per-view",
                    help="a zoom drawn per view (the benches' renders so far) or one focal "
                         "length for the whole walk, as one camera gives")
    args = ap.parse_args()
    torch.set_num_threads(1)
    meshes = [o for o in list_objects()[args.split] if o.source != "procedural"]
    obj = meshes[args.object % len(meshes)]
    rng = np.random.default_rng(args.object)
    frames, boxes, Ks, R = turntable(obj, args.views, rng, args.frame, 1.0, args.lens == "one")
    (args.out / "images").mkdir(parents=True, exist_ok=True)
    gt, bboxes = [], {}
    for k in range(0, args.views, args.every):
        name = f"{k:02d}.png"
        Image.fromarray(frames[k]).save(args.out / "images" / name)
        bboxes[name] = [float(v) for v in np.clip(boxes[k], 0, args.frame)]  # jitter may overrun
        gt.append({"file": f"images/{name}", "width": args.frame, "height": args.frame,
                   "K": Ks[k].tolist(), "R": R[k].tolist(), "t": [0.0, 0.0, 3.0]})
    (args.out / "bboxes.json").write_text(json.dumps(bboxes))
    convention = "opencv world-to-camera: x_cam = R @ X_world + t"
    (args.out / "cameras_gt.json").write_text(json.dumps({"convention": convention, "frames": gt}))
    print(f"{obj.name} ({obj.source}): {len(gt)} views in {args.out}")


if __name__ == "__main__":
    main()
