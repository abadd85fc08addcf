"""Bench: the learned model's check on the reconstruction's cameras (inference/learned_check.py).

For each cell (posed photo set or render folder, N, draw: `hybrid_v2.linked_cells`), our
reconstruction runs once, as `relpose solve` runs it; then, on the same pairwise table:
- the log density ratio of every edge between kept cameras, split by whether the geometry got
  that relative rotation right (error < 15°): count and min / median / max of each side;
- the cameras each threshold drops, and hybrid v2's Acc@30 without the check and with the
  camera check alone at each threshold, beside the learned solve alone;
- the score gap: how far the hybrid's cameras fall below the learned joint solution in the
  learned joint score (nats per ordered pair), without the check and with it at CONTRADICTED
  (a fallback rule on it was tried and dropped: RESULTS.md).
One JSON line per cell with --jsonl; the summary table at the end: mean Acc@30 per set and the
cells where hybrid falls more than 0.02 below the learned solve.

    python bench/learned_check.py /tmp/tt_val/obj1 /tmp/tt_val/obj3 --ns 10,20 --draws 1
    python bench/learned_check.py ../shared/photos/posed/gold_cape --ns 10,20 --draws 3
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cell_arguments, linked_cells  # noqa: E402

from relpose_cli.data.folder import keypoint_region, load_crops  # noqa: E402
from relpose_cli.data.images import to_tensor  # noqa: E402
from relpose_cli.eval.metrics import rotation_errors  # noqa: E402
from relpose_cli.inference import learned_check  # noqa: E402
from relpose_cli.inference.colmap_engine import reconstruct  # noqa: E402
from relpose_cli.inference.options import SolveOptions  # noqa: E402
from relpose_cli.inference.pipeline import (  # noqa: E402
    build_scorer,
    colmap_hybrid_rotations,
    pairwise_accuracy,
    solve_on,
)
from relpose_cli.inference.solvers.base import joint_score  # noqa: E402
from relpose_cli.model.weights import load_model  # noqa: E402


def _spread(values: list[float]) -> str:
    if not values:
        return "0"
    return f"{len(values)}: {min(values):.1f} / {float(np.median(values)):.1f} / {max(values):.1f}"


def run_cell(model, ps, thresholds: list[float], default: float) -> dict:
    crops = load_crops(ps, model.image_size)
    images = to_tensor([c.image for c in crops])
    R_gt = np.stack([ps.gt[name].R for name in ps.names])
    with torch.no_grad():
        scorer = build_scorer(model, images)
        learned = solve_on(scorer).rotations.numpy()
    boxes, masks = keypoint_region(ps)
    recon = reconstruct(ps.paths, ps.sizes, boxes, ps.orientations, masks=masks)
    keys, ratio = learned_check.log_density_ratios(scorer, recon.rotations)
    right, wrong = [], []
    for a, i in enumerate(keys):
        for b, j in enumerate(keys[a + 1:], a + 1):
            err = rotation_errors(recon.rotations[j] @ recon.rotations[i].T,
                                  R_gt[j] @ R_gt[i].T)
            (right if err < 15 else wrong).append(float(ratio[a, b]))
    row = {"n": len(ps), "kept": keys, "right edges": _spread(right),
           "wrong edges": _spread(wrong), "learned": pairwise_accuracy(learned, R_gt)[30.0]}
    with torch.no_grad():
        plain = colmap_hybrid_rotations(model, images, recon, SolveOptions(check=False),
                                        scorer=scorer)
        row["hybrid"] = pairwise_accuracy(plain.rotations.numpy(), R_gt)[30.0]
        best = float(joint_score(scorer, torch.as_tensor(learned).double()))

        def gap(R: torch.Tensor) -> float:  # learned joint score lost, nats per ordered pair
            return (best - float(joint_score(scorer, R.double()))) / (len(ps) * (len(ps) - 1))

        row["score gap"] = gap(plain.rotations)
        for t in thresholds:
            learned_check.CONTRADICTED = t
            res = colmap_hybrid_rotations(model, images, recon, scorer=scorer)
            row[f"check {t:g}"] = pairwise_accuracy(res.rotations.numpy(), R_gt)[30.0]
            row[f"dropped {t:g}"] = res.settings.get("colmap_contradicted", [])
            if res.settings.get("colmap_used"):
                row[f"gap {t:g}"] = gap(res.rotations)
        learned_check.CONTRADICTED = default
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cell_arguments(ap, "10,20", 1)
    ap.add_argument("--thresholds", default="-3,-5,-8", help="comma-separated nats")
    args = ap.parse_args()
    thresholds = [float(v) for v in args.thresholds.split(",")]
    default = learned_check.CONTRADICTED
    torch.set_num_threads(2)
    model = load_model(None)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores\n")
    cols = ["hybrid"] + [f"check {t:g}" for t in thresholds]
    print("| set | N | draw | kept | right edges (n: min / median / max) | wrong edges | "
          "learned | " + " | ".join(cols) + f" | dropped at {default:g} | "
          "score gap before / after |")
    print("|---|---|---|---|---|---|---|" + "---|" * (len(cols) + 2))
    by_set: dict[str, list[dict]] = defaultdict(list)
    for label_set, n, label, ps in linked_cells(args.folders, args.ns, args.draws,
                                                reference=args.reference):
        row = {"set": label_set, "draw": label, **run_cell(model, ps, thresholds, default)}
        by_set[label_set].append(row)
        if args.jsonl:
            with args.jsonl.open("a") as f:
                f.write(json.dumps(row) + "\n")
        print(f"| {label_set} | {n} | {label} | {len(row['kept'])} | {row['right edges']} | "
              f"{row['wrong edges']} | {100 * row['learned']:.1f} | "
              + " | ".join(f"{100 * row[c]:.1f}" for c in cols)
              + f" | {row.get(f'dropped {default:g}', [])} | "
              f"{row['score gap']:.2f} / {row.get(f'gap {default:g}', 0.0):.2f} |",
              flush=True)
    print("\n| set | cells | learned | " + " | ".join(cols) + " |")
    print("|---|---|---|" + "---|" * len(cols))
    rows = [r for rs in by_set.values() for r in rs]
    for name, rs in [*by_set.items(), ("**all**", rows)]:
        below = {c: sum(r[c] < r["learned"] - 0.02 for r in rs) for c in cols}
        print(f"| {name} | {len(rs)} | {100 * np.mean([r['learned'] for r in rs]):.1f} | "
              + " | ".join(f"{100 * np.mean([r[c] for r in rs]):.1f} ({below[c]} below)"
                           for c in cols) + " |")
    print(f"\n(below: cells more than 2 points under the learned solve; load average "
          f"{os.getloadavg()[0]:.2f})")


if __name__ == "__main__":
    main()
