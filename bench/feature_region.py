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
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hybrid_v2 import cell_arguments, geometry_scores, linked_cells  # noqa: E402

from relpose_cli.data.folder import crop_boxes  # noqa: E402
from relpose_cli.inference import colmap_engine as ce  # noqa: E402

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
    acc, _ = geometry_scores(rec.rotations, np.stack([ps.gt[name].R for name in ps.names]))
    return {"registered": round(len(rec.rotations) / len(ps), 3),
            "acc30": round(acc, 3), "s": round(seconds, 2),
            "load": round(os.getloadavg()[0], 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cell_arguments(ap, "5,10,20", 1)
    args = ap.parse_args()
    print("| set | N | draw | " + " | ".join(f"{r} {f}/{o}" for r, f, o in CONFIGS)
          + " |  (registered, Acc@30, seconds)")
    print("|---|---|---|" + "---|" * len(CONFIGS))
    for label_set, n, label, ps in linked_cells(args.folders, args.ns, args.draws,
                                                reference=args.reference):
        boxes = crop_boxes(ps)
        row = []
        for region, features, octave in CONFIGS:
            r = run(ps, boxes, region, features, octave)
            row.append(f"{r['registered']:.2f} {r['acc30']:.2f} {r['s']:.0f}")
            if args.jsonl:
                with args.jsonl.open("a") as fh:
                    fh.write(json.dumps({
                        "set": label_set, "n": n, "draw": label, "region": region,
                        "features": features, "octave": octave, **r}) + "\n")
        print(f"| {label_set} | {n} | {label} | " + " | ".join(row) + " |", flush=True)

if __name__ == "__main__":
    main()
