"""Bench: matching every photo pair against a shortlist (`inference/pair_shortlist.py`).

`colmap_engine.reconstruct` (as `relpose solve` calls it: whole photos unless the background
stands still, shared camera, focal self-calibration, global mapper) on subsets of posed sets,
matching every pair or only a shortlist of the best share of pairs (plus each photo's best
partners) by the cheap count of `pair_shortlist.match_counts`. Prints, per set, N and draw:
images registered, Acc@30 over all ordered pairs (identity where unregistered), Acc@30 over the
pairs of registered images, and the seconds of the reconstruction, with the load average. One
JSON line per run (--jsonl).

    python bench/pair_shortlist.py ../shared/photos/posed/gold_cape --ns 20 --draws 3
    python bench/pair_shortlist.py ../shared/photos/posed/gold_cape --report rows.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hybrid_v2 import cell_arguments, geometry_scores, linked_cells  # noqa: E402

from relpose_cli.data.folder import keypoint_region  # noqa: E402
from relpose_cli.inference import colmap_engine as ce  # noqa: E402
from relpose_cli.inference import pair_shortlist as sl  # noqa: E402

CONFIGS = [("every pair", None, None), ("0.25 + 2", 0.25, 2), ("0.35 + 3", 0.35, 3)]


def run(ps, region, share: float | None, per_image: int | None) -> dict:
    """One reconstruction of the photo set `ps` -> registered share, accuracies, seconds."""
    ce.SHORTLIST = share is not None
    if share is not None:
        sl.SHORTLIST_SHARE, sl.SHORTLIST_PER_IMAGE = share, per_image
    t = time.perf_counter()
    rec = ce.reconstruct(ps.paths, ps.sizes, region[0], ps.orientations, masks=region[1])
    seconds = time.perf_counter() - t
    acc, among = geometry_scores(rec.rotations, np.stack([ps.gt[name].R for name in ps.names]))
    acc_reg = float("nan") if among is None else among
    return {"registered": round(len(rec.rotations) / len(ps), 3), "acc30": round(acc, 3),
            "acc30_registered": round(acc_reg, 3), "s": round(seconds, 2),
            "load": round(os.getloadavg()[0], 1)}


def report(rows: list[dict]) -> None:
    """Means over the draws of each set and N, per configuration."""
    keys = sorted({(r["set"], r["n"]) for r in rows})
    print("| set | N | draws | " + " | ".join(c for c, _, _ in CONFIGS)
          + " |  (mean registered, Acc@30, Acc@30 among registered, seconds)")
    print("|---|---|---|" + "---|" * len(CONFIGS))
    for s, n in keys:
        cells_ = []
        draws = 0
        for name, _, _ in CONFIGS:
            sel = [r for r in rows if r["set"] == s and r["n"] == n and r["config"] == name]
            draws = max(draws, len(sel))
            if not sel:
                cells_.append("–")
                continue
            m = {k: statistics.fmean(r[k] for r in sel if r[k] == r[k]) if any(
                r[k] == r[k] for r in sel) else float("nan")
                 for k in ("registered", "acc30", "acc30_registered", "s")}
            cells_.append(f"{m['registered']:.2f} {m['acc30']:.2f} {m['acc30_registered']:.2f} "
                          f"{m['s']:.1f}")
        print(f"| {s} | {n} | {draws} | " + " | ".join(cells_) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cell_arguments(ap, "20", 3, folders="*")
    ap.add_argument("--report", type=Path, help="only summarise the rows of this JSONL file")
    args = ap.parse_args()
    if args.report:
        report([json.loads(line) for line in args.report.read_text().splitlines() if line])
        return
    rows = []
    print("| set | N | draw | " + " | ".join(c for c, _, _ in CONFIGS)
          + " |  (registered, Acc@30, Acc@30 among registered, seconds)")
    print("|---|---|---|" + "---|" * len(CONFIGS))
    for label_set, n, label, ps in linked_cells(args.folders, args.ns, args.draws,
                                                reference=args.reference):
        region = keypoint_region(ps)
        out = []
        for name, share, per_image in CONFIGS:
            r = {"set": label_set, "n": n, "draw": label, "config": name,
                 **run(ps, region, share, per_image)}
            rows.append(r)
            out.append(f"{r['registered']:.2f} {r['acc30']:.2f} "
                       f"{r['acc30_registered']:.2f} {r['s']:.0f}")
            if args.jsonl:
                with args.jsonl.open("a") as fh:
                    fh.write(json.dumps(r) + "\n")
        print(f"| {label_set} | {n} | {label} | " + " | ".join(out) + " |", flush=True)
    report(rows)


if __name__ == "__main__":
    main()
