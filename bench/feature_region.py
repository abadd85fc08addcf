"""Bench: where the engine's SIFT keypoints come from (object boxes or whole photos) and how many.

`colmap_engine.reconstruct` (as `relpose solve` calls it: shared camera, focal self-calibration,
global mapper) on subsets of posed sets, with keypoints inside the object's square crop box or on
the whole photo, at several SIFT budgets (max features, first octave). Prints, per set, N and
draw: images registered, Acc@30 over all ordered pairs (identity where unregistered) and the
seconds of the reconstruction, with the load average. One JSON line per run (--jsonl).

Sets without cameras (the CO3D frames) take plain incremental COLMAP on all their frames as the
reference (`--reference colmap`, as `bench/hybrid_v2.py`), drawing from the frames it registers.

    python bench/feature_region.py ../shared/photos/posed/gold_cape --ns 10,20 --draws 1
    python bench/feature_region.py ../shared/photos/co3d_subset/*/* --reference colmap --ns 3,5
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autobox_solve import _link_set  # noqa: E402  (symlinked subsets of a posed set)
from hybrid_v2 import colmap_reference  # noqa: E402  (COLMAP-from-all-frames reference)

from relpose_cli.data.folder import crop_boxes, load_crops, load_photo_set  # noqa: E402
from relpose_cli.data.sampling import draws  # noqa: E402
from relpose_cli.inference import colmap_engine as ce  # noqa: E402
from relpose_cli.inference.pipeline import pairwise_accuracy  # noqa: E402

CONFIGS = [  # (keypoints from, max features, first octave)
    ("box", 8192, -1), ("whole", 8192, -1), ("whole", 4096, -1), ("box", 4096, -1),
    ("whole", 8192, 0),
]


def run(ps, boxes, region: str, features: int, octave: int) -> dict:
    """One reconstruction of the photo set `ps` -> registered share, Acc@30, seconds."""
    ce.MAX_FEATURES, ce.FIRST_OCTAVE = features, octave
    t = time.perf_counter()
    rec = ce.reconstruct(ps.paths, ps.sizes, boxes if region == "box" else None, ps.orientations)
    seconds = time.perf_counter() - t
    R_gt = np.stack([ps.gt[name].R for name in ps.names])
    R = np.tile(np.eye(3), (len(ps), 1, 1))
    for k, r in rec.rotations.items():
        R[k] = r
    return {"registered": round(len(rec.rotations) / len(ps), 3),
            "acc30": round(pairwise_accuracy(R, R_gt)[30.0], 3), "s": round(seconds, 2),
            "load": round(os.getloadavg()[0], 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--ns", default="5,10,20")
    ap.add_argument("--draws", type=int, default=1, help="random draws besides uniform")
    ap.add_argument("--reference", choices=("gt", "colmap"), default="gt")
    ap.add_argument("--jsonl", type=Path)
    args = ap.parse_args()
    print("| set | N | draw | " + " | ".join(f"{r} {f}/{o}" for r, f, o in CONFIGS)
          + " |  (registered, Acc@30, seconds)")
    print("|---|---|---|" + "---|" * len(CONFIGS))
    with tempfile.TemporaryDirectory(prefix="relpose-region-") as refs:
        for f_idx, folder in enumerate(args.folders):
            root = folder
            if args.reference == "colmap":
                root = colmap_reference(folder, Path(refs) / str(f_idx))
                if root is None:
                    continue
            src = load_photo_set(root)
            label_set = "/".join(folder.parts[-2:])
            for n in (int(v) for v in args.ns.split(",")):
                if n > len(src):
                    continue
                for label, idx in draws(len(src), n, args.draws, 0):
                    with tempfile.TemporaryDirectory() as tmp:
                        sub = Path(tmp) / "set"
                        _link_set(src, idx, sub, with_masks=(src.root / "masks").is_dir())
                        if (src.root / "bboxes.json").is_file():
                            (sub / "bboxes.json").symlink_to((src.root / "bboxes.json").resolve())
                        ps = load_photo_set(sub, box="auto")
                        boxes = crop_boxes(ps, load_crops(ps, 224))
                        cells = []
                        for region, features, octave in CONFIGS:
                            r = run(ps, boxes, region, features, octave)
                            cells.append(f"{r['registered']:.2f} {r['acc30']:.2f} {r['s']:.0f}")
                            if args.jsonl:
                                with args.jsonl.open("a") as fh:
                                    fh.write(json.dumps({
                                        "set": label_set, "n": n, "draw": label,
                                        "region": region, "features": features,
                                        "octave": octave, **r}) + "\n")
                    print(f"| {label_set} | {n} | {label} | " + " | ".join(cells) + " |",
                          flush=True)


if __name__ == "__main__":
    main()
