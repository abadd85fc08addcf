"""Bench: hybrid v2 (`--geometry colmap`) against COLMAP alone and the learned model alone.

For each N and draw of a posed photo set (uniform frames, then seeded random draws), on a
temporary folder of symlinks (with the set's masks/ or bboxes.json when it has them): one pycolmap
reconstruction (`inference/colmap_engine.py`: one shared camera, features inside the object
boxes, exhaustive matching, global mapper) gives
- COLMAP alone: its rotations, the identity for images it did not register (the paper's rule);
- hybrid v2: its cameras kept where it registered at least MIN_REGISTERED images, the learned
  energies placing the rest (`pipeline.colmap_hybrid_rotations`);
and the learned model alone is `estimate_rotations` (geometry off). Acc@15 / Acc@30 over all
ordered pairs against cameras_gt.json, the registered share, the focal COLMAP refined and the
seconds of each part.

    python bench/hybrid_v2.py ../shared/photos/posed/gold_cape --ns 5,10,20 --draws 3
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autobox_solve import _link_set  # noqa: E402  (symlinked subsets of a posed set)

from relpose_cli.data.folder import keypoint_boxes, load_crops, load_photo_set  # noqa: E402
from relpose_cli.data.images import to_tensor  # noqa: E402
from relpose_cli.data.sampling import draws  # noqa: E402
from relpose_cli.inference.colmap_engine import reconstruct  # noqa: E402
from relpose_cli.inference.pipeline import (  # noqa: E402
    colmap_hybrid_rotations,
    estimate_rotations,
    pairwise_accuracy,
)
from relpose_cli.model.weights import load_model  # noqa: E402

METHODS = ("COLMAP alone", "learned alone", "hybrid v2")


def run_draw(src, idx, model) -> dict:
    with tempfile.TemporaryDirectory(prefix="relpose-hybrid-v2-") as tmp:
        folder = Path(tmp) / "set"
        _link_set(src, idx, folder, with_masks=(src.root / "masks").is_dir())
        if (src.root / "bboxes.json").is_file():  # a mapping by name fits any subset
            (folder / "bboxes.json").symlink_to((src.root / "bboxes.json").resolve())
        ps = load_photo_set(folder, box="auto")
        crops = load_crops(ps, model.image_size)
        images = to_tensor([c.image for c in crops])
        R_gt = np.stack([ps.gt[n].R for n in ps.names])
        t0 = time.perf_counter()
        recon = reconstruct(ps.paths, ps.sizes, keypoint_boxes(ps, crops), ps.orientations)
        t1 = time.perf_counter()
        with torch.no_grad():
            learned = estimate_rotations(model, images).rotations.numpy()
            t2 = time.perf_counter()
            hybrid = colmap_hybrid_rotations(model, images, recon).rotations.numpy()
            t3 = time.perf_counter()
    colmap = np.tile(np.eye(3), (len(idx), 1, 1))
    for k, R in recon.rotations.items():
        colmap[k] = R
    return {"COLMAP alone": pairwise_accuracy(colmap, R_gt),
            "learned alone": pairwise_accuracy(learned, R_gt),
            "hybrid v2": pairwise_accuracy(hybrid, R_gt),
            "registered": len(recon.rotations) / len(idx), "focal": recon.focal,
            "s_colmap": t1 - t0, "s_learned": t2 - t1, "s_hybrid": t3 - t2}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="photo set with images/ and cameras_gt.json")
    ap.add_argument("--ns", default="5,10,20")
    ap.add_argument("--draws", type=int, default=3, help="random draws besides uniform")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(2)
    src = load_photo_set(args.folder)
    model = load_model(None)
    true_f = np.median([g.K[0, 0] for g in (src.gt or {}).values()])
    print(f"{args.folder.name}: {len(src)} photos, true focal {true_f:.0f} px; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores\n")
    print("| N | draw | " + " | ".join(f"{m} Acc@15 / 30" for m in METHODS)
          + " | registered | focal | COLMAP s | learned s | hybrid s (after COLMAP) |")
    print("|---|---|" + "---|" * (len(METHODS) + 5))
    rows = []
    for n in (int(v) for v in args.ns.split(",")):
        for label, idx in draws(len(src), n, args.draws, args.seed):
            r = run_draw(src, idx, model)
            rows.append((n, r))
            focal = f"{r['focal']:.0f}" if r["focal"] else "–"
            print(f"| {n} | {label} | " + " | ".join(
                f"{100 * r[m][15.0]:.1f} / {100 * r[m][30.0]:.1f}" for m in METHODS)
                + f" | {r['registered']:.2f} | {focal} | {r['s_colmap']:.1f} | "
                f"{r['s_learned']:.1f} | {r['s_hybrid']:.1f} |", flush=True)
    print("\nmean Acc@30 (%) over draws:\n")
    print("| N | draws | " + " | ".join(METHODS) + " | hybrid − best other |")
    print("|---|---|" + "---|" * (len(METHODS) + 1))
    for n in sorted({r[0] for r in rows}):
        a = {m: np.mean([100 * r[m][30.0] for k, r in rows if k == n]) for m in METHODS}
        best = max(a["COLMAP alone"], a["learned alone"])
        print(f"| {n} | {sum(k == n for k, _ in rows)} | "
              + " | ".join(f"{a[m]:.1f}" for m in METHODS) + f" | {a['hybrid v2'] - best:+.1f} |")


if __name__ == "__main__":
    main()
