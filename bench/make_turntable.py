"""Render a photo folder for `bench/solve_end_to_end.py`: a turntable of one validation mesh.

Writes OUT/images/NN.png (full frames), OUT/bboxes.json and OUT/cameras_gt.json (DESIGN.md
format), the layout `relpose solve` reads. `--every K` keeps every K-th view, so a 5-image set is
a subset of the 20-image one. Needs the meshes in ../shared/meshes (read, never copied).

    python bench/make_turntable.py /tmp/turntable20 --views 20
    python bench/make_turntable.py /tmp/turntable5 --views 20 --every 4
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hybrid import turntable  # noqa: E402  (the benchmark's own turntable renderer)

from relpose_cli.synthetic.objects import list_objects  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--views", type=int, default=20, help="views rendered around the object")
    ap.add_argument("--every", type=int, default=1, help="keep every K-th view")
    ap.add_argument("--frame", type=int, default=512, help="frame size in pixels")
    ap.add_argument("--object", type=int, default=0, help="index among the validation meshes")
    args = ap.parse_args()
    torch.set_num_threads(1)
    val = [o for o in list_objects()["val"] if o.source != "procedural"]
    obj = val[args.object % len(val)]
    rng = np.random.default_rng(args.object)
    frames, boxes, Ks, R = turntable(obj, args.views, rng, args.frame, 1.0)
    (args.out / "images").mkdir(parents=True, exist_ok=True)
    gt, bboxes = [], {}
    for k in range(0, args.views, args.every):
        name = f"{k:02d}.png"
        Image.fromarray(frames[k]).save(args.out / "images" / name)
        bboxes[name] = [float(v) for v in boxes[k]]
        gt.append({"file": f"images/{name}", "width": args.frame, "height": args.frame,
                   "K": Ks[k].tolist(), "R": R[k].tolist(), "t": [0.0, 0.0, 3.0]})
    (args.out / "bboxes.json").write_text(json.dumps(bboxes))
    convention = "opencv world-to-camera: x_cam = R @ X_world + t"
    (args.out / "cameras_gt.json").write_text(json.dumps({"convention": convention, "frames": gt}))
    print(f"{obj.name} ({obj.source}): {len(gt)} views in {args.out}")


if __name__ == "__main__":
    main()
