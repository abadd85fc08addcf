"""Generate the bundled `sample_images/` photo sets from procedural objects (never shared meshes).

Each set is `sample_images/<name>/images/view_XX.jpg` (full, uncropped frames: the object is
off-centre on a procedural background), `cameras_gt.json` (DESIGN.md format, OpenCV
world-to-camera, world origin = object centre) and `bboxes.json` (file name -> [x1, y1, x2, y2],
the tight box of the rendered object mask, pixel edges). Run:
`python -m relpose_cli.synthetic.samples [--out sample_images]`.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np

from relpose_cli.io import atomic_path, write_text_atomic
from relpose_cli.synthetic.backgrounds import background
from relpose_cli.synthetic.crops import Degrade, mask_box
from relpose_cli.synthetic.objects import load_object
from relpose_cli.synthetic.procedural import procedural_spec
from relpose_cli.synthetic.render import Camera, Lights
from relpose_cli.synthetic.sequences import render_frame
from relpose_cli.synthetic.viewpoints import look_at_np

CONVENTION = "opencv world-to-camera: x_cam = R @ X_world + t"
# (set name, procedural category, instance seed, number of views, rng seed)
SETS = [("mug", "mug", 7, 10, 1), ("toy_car", "toy_car", 3, 10, 2), ("robot", "robot", 5, 8, 3)]
WIDTH, HEIGHT = 320, 240


def _camera(rng: np.random.Generator) -> Camera:
    """A band camera (elevation 5-45°) looking at a point near the object, so it is off-centre."""
    az = rng.uniform(0, 2 * math.pi)
    el = math.radians(rng.uniform(5, 45))
    d = rng.uniform(3.2, 4.2)
    centre = d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    target = rng.uniform(-0.35, 0.35, 3)
    R = look_at_np(centre - target, np.array([0.0, 0.0, 1.0]))
    roll = math.radians(rng.uniform(-8, 8))
    c, s = math.cos(roll), math.sin(roll)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R
    t = -R @ centre
    f = rng.uniform(300, 380)
    return Camera(R, t, f, f, WIDTH / 2, HEIGHT / 2, WIDTH, HEIGHT)


def make_set(out: Path, name: str, category: str, seed: int, n_views: int, rng_seed: int) -> Path:
    """Render one photo set into out/name and return its folder."""
    rng = np.random.default_rng(rng_seed)
    spec = procedural_spec(category, seed)
    obj = load_object(spec)
    lights = Lights.random(rng)
    folder = out / name
    (folder / "images").mkdir(parents=True, exist_ok=True)
    degrade = Degrade(rng, 0.5)
    degrade.jpeg = 0  # saved once as JPEG below
    style = ["gradient", "noise"][rng_seed % 2]
    scene = background(rng, 2 * WIDTH, style, rng.uniform(60, 200, 3))  # one backdrop per set
    frames, boxes = [], {}
    for v in range(n_views):
        for _ in range(50):  # redraw until the object is fully inside the frame
            cam = _camera(rng)
            x0, y0 = int(rng.integers(0, WIDTH)), int(rng.integers(0, 2 * WIDTH - HEIGHT))
            bg = scene[y0:y0 + HEIGHT, x0:x0 + WIDTH]
            img, alpha = render_frame(obj, cam, lights, np.ascontiguousarray(bg))
            box = mask_box(alpha)
            if box is not None and box[0] > 2 and box[1] > 2 and box[2] < WIDTH - 2 \
                    and box[3] < HEIGHT - 2:
                break
        file = f"view_{v:02d}.jpg"
        rgb = degrade(img)
        with atomic_path(folder / "images" / file) as tmp:
            ok, enc = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            tmp.write_bytes(enc.tobytes())
        boxes[file] = [float(x) for x in box]
        frames.append(dict(file=f"images/{file}", width=WIDTH, height=HEIGHT,
                           K=np.round(cam.K, 6).tolist(), R=np.round(cam.R, 9).tolist(),
                           t=np.round(cam.t, 9).tolist()))
    gt = dict(convention=CONVENTION, object=spec.name, symmetry=spec.symmetry, frames=frames)
    write_text_atomic(folder / "cameras_gt.json", json.dumps(gt, indent=1) + "\n")
    write_text_atomic(folder / "bboxes.json", json.dumps(boxes, indent=1) + "\n")
    return folder


def main(argv: list[str] | None = None) -> int:
    """Write every sample set; returns the exit code."""
    ap = argparse.ArgumentParser(prog="python -m relpose_cli.synthetic.samples")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[2] / "sample_images"))
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name, cat, seed, n, rs in SETS:
        make_set(out, name, cat, seed, n, rs)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
