"""Bench: variants of the geometric engine side by side (which SIFT extractor).

For each N and draw of posed photo sets, `colmap_engine.reconstruct` runs as `relpose solve`
runs it (features where `folder.keypoint_region` says, no --focal) once per variant (VARIANTS:
module settings of `colmap_engine`), the variants alternating in the same process so the
machine's load hits them alike. Printed per cell and variant: seconds of the whole
reconstruction, images registered (supported), verified edges, Acc@30 of the reconstruction
alone (identity where unregistered, the paper's rule) and of hybrid v2 (the bundled model
placing the rest); then the sums per set and N.

    python bench/engine_variants.py ../shared/photos/posed/gold_cape --ns 3,5,10,20 --draws 3 \
        --variants "colmap SIFT,opencv SIFT"
    python bench/engine_variants.py ../shared/photos/co3d_subset/*/* --reference colmap \
        --ns 3,5,10 --variants "colmap SIFT,opencv SIFT"

Commit 074d268 also had an incremental-mapper retry ("no retry", "incremental retry": RESULTS.md,
"Hybrid v2, eighth stage").
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hybrid_v2 import cell_arguments, geometry_scores, linked_cells  # noqa: E402

from relpose_cli.data.folder import keypoint_region, load_crops  # noqa: E402
from relpose_cli.data.images import to_tensor  # noqa: E402
from relpose_cli.inference import colmap_engine  # noqa: E402
from relpose_cli.inference.pipeline import (  # noqa: E402
    build_scorer,
    colmap_hybrid_rotations,
    pairwise_accuracy,
)
from relpose_cli.model.weights import load_model  # noqa: E402

VARIANTS = {  # name -> colmap_engine settings (the others stay as they are)
    "colmap SIFT": {"EXTRACTOR": "colmap"},
    "opencv SIFT": {"EXTRACTOR": "opencv"},
}


def run_cell(ps, model, variants: list[str]) -> dict[str, dict]:
    crops = load_crops(ps, model.image_size)
    images = to_tensor([c.image for c in crops])
    boxes, masks = keypoint_region(ps)
    R_gt = np.stack([ps.gt[n].R for n in ps.names])
    with torch.no_grad():
        scorer = build_scorer(model, images, False)
    out = {}
    for name in variants:
        saved = {k: getattr(colmap_engine, k) for k in VARIANTS[name]}
        for k, v in VARIANTS[name].items():
            setattr(colmap_engine, k, v)
        t = time.perf_counter()
        try:
            recon = colmap_engine.reconstruct(ps.paths, ps.sizes, boxes, ps.orientations,
                                              masks=masks)
        finally:
            for k, v in saved.items():
                setattr(colmap_engine, k, v)
        seconds = time.perf_counter() - t
        with torch.no_grad():
            hybrid = colmap_hybrid_rotations(model, images, recon, scorer=scorer)
        out[name] = {"s": seconds, "registered": len(recon.rotations),
                     "edges": recon.verified_edges,
                     "geometry": geometry_scores(recon.rotations, R_gt)[0],
                     "hybrid": pairwise_accuracy(hybrid.rotations.numpy(), R_gt)[30.0]}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    cell_arguments(ap, "3,5,10,20", 3)
    ap.add_argument("--variants", default="colmap SIFT,opencv SIFT",
                    help=f"comma-separated, of: {', '.join(VARIANTS)}")
    args = ap.parse_args()
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    model = load_model(None)
    print("| set | N | draw | " + " | ".join(
        f"{e}: s / registered / edges / geometry / hybrid Acc@30" for e in variants) + " |")
    print("|---|---|---|" + "---|" * len(variants))
    sums: dict[tuple[str, int], dict[str, np.ndarray]] = defaultdict(
        lambda: {e: np.zeros(5) for e in variants})
    for label_set, n, label, ps in linked_cells(args.folders, args.ns, args.draws,
                                                reference=args.reference):
        row = run_cell(ps, model, variants)
        print(f"| {label_set} | {n} | {label} | " + " | ".join(
            f"{r['s']:.2f} / {r['registered']} / {r['edges']} / {100 * r['geometry']:.1f} / "
            f"{100 * r['hybrid']:.1f}" for r in row.values()) + " |", flush=True)
        for e, r in row.items():
            sums[(label_set, n)][e] += [r["s"], r["registered"], r["edges"], r["geometry"],
                                       r["hybrid"]]
        if args.jsonl:
            with args.jsonl.open("a") as fh:
                fh.write(json.dumps({"set": label_set, "n": n, "draw": label, **row}) + "\n")
    print("\nsums over draws (seconds, registered, edges) and means (Acc@30 %):\n")
    print("| set | N | " + " | ".join(f"{e}: s / registered / edges / geometry / hybrid"
                                      for e in variants) + " |")
    print("|---|---|" + "---|" * len(variants))
    for (label_set, n), by in sums.items():
        draws = args.draws + 1
        print(f"| {label_set} | {n} | " + " | ".join(
            f"{v[0]:.1f} / {v[1]:.0f} / {v[2]:.0f} / {100 * v[3] / draws:.1f} / "
            f"{100 * v[4] / draws:.1f}" for v in by.values()) + " |")


if __name__ == "__main__":
    main()
