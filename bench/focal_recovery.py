"""Bench: the focal `relpose solve` writes for photos without EXIF, against the true focal.

For each N and draw of posed photo sets whose photos share one lens and carry their true K in
cameras_gt.json (posed/gold_cape; renders of `bench/make_turntable.py --lens one`), the
reconstruction runs as `relpose solve` runs it (`colmap_engine.reconstruct`, features where
`folder.keypoint_region` says, no --focal), and the written focal is chosen as the command
chooses it (`api.final_focal`): the mapper's refined focal when it registered at least
MIN_REGISTERED images, else the view graph's self-calibration, else the calibration's check
mapper's bundle adjustment, else the 60° default. Printed per cell: verified view-graph edges
(`focal_calibration.count_verified_edges`), registered images, each candidate focal, the written
one, its source and its error against the truth; then
how many cells with at least 3 verified edges are within 5 % (issue 18's criterion).

    python bench/focal_recovery.py ../shared/photos/posed/gold_cape /tmp/tt_one/obj0 \
        --ns 3,5,10,20 --draws 3
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cell_arguments, linked_cells  # noqa: E402

from relpose_cli.api import final_focal  # noqa: E402
from relpose_cli.data.folder import keypoint_region  # noqa: E402
from relpose_cli.geometry.cameras import default_focal  # noqa: E402
from relpose_cli.inference.colmap_engine import reconstruct  # noqa: E402

MIN_EDGES = 3
TOLERANCE = 0.05


def true_focal(ps) -> float | None:
    """The set's one true focal in displayed pixels, None when the views' focals differ."""
    focals = []
    for name, (w, _) in zip(ps.names, ps.sizes, strict=True):
        cam = ps.gt[name]
        focals.append(cam.K[0, 0] * w / cam.width)
    return float(np.median(focals)) if np.ptp(focals) <= 1e-3 * np.median(focals) else None


def run_cell(ps) -> dict:
    boxes, masks = keypoint_region(ps)
    recon = reconstruct(ps.paths, ps.sizes, boxes, ps.orientations, masks=masks)
    written, _ = final_focal(ps, recon, None, "default")
    f = None if written is None else float(written[0])
    source = ("default" if f is None else "mapper" if f == recon.focal
              else "view graph" if f == recon.calibrated_focal else "check BA")
    return {"edges": recon.verified_edges, "registered": len(recon.rotations),
            "mapper": recon.focal, "view graph": recon.calibrated_focal,
            "check BA": recon.bundle_adjusted_focal, "written": f, "source": source}


def _px(f: float | None) -> str:
    return "–" if f is None else f"{f:,.0f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    cell_arguments(ap, "3,5,10,20", 3, reference=False)
    ap.add_argument("--jsonl", type=Path, help="also append one JSON row per cell here")
    args = ap.parse_args()
    print("| set | N | draw | verified edges | registered | mapper | view graph | check BA | "
          "written (source) | true | error |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    judged, within, failures = 0, 0, []
    for label_set, n, label, ps in linked_cells(args.folders, args.ns, args.draws):
        truth = true_focal(ps)
        if truth is None:
            print(f"| {label_set} | {n} | {label} | (the views' focals differ: skipped) |")
            continue
        row = run_cell(ps)
        f = row["written"] if row["written"] is not None else _default_focal(ps)
        err = f / truth - 1
        print(f"| {label_set} | {n} | {label} | {row['edges']} | {row['registered']} | "
              f"{_px(row['mapper'])} | {_px(row['view graph'])} | {_px(row['check BA'])} | "
              f"{f:,.0f} ({row['source']}) "
              f"| {truth:,.0f} | {100 * err:+.1f} % |", flush=True)
        if row["edges"] >= MIN_EDGES:
            judged += 1
            within += abs(err) <= TOLERANCE
            if abs(err) > TOLERANCE:
                failures.append(f"{label_set} N={n} {label}")
        if args.jsonl:
            with args.jsonl.open("a") as fh:
                fh.write(json.dumps({"set": label_set, "n": n, "draw": label, **row,
                                     "true": truth, "error": err}) + "\n")
    print(f"\ncells with >= {MIN_EDGES} verified edges: {within} of {judged} within "
          f"{100 * TOLERANCE:.0f} %" + (f"; outside: {', '.join(failures)}" if failures else ""))


def _default_focal(ps) -> float:
    """The focal the cameras get when nothing is written: the 60° default field of view."""
    return default_focal(*ps.sizes[0])


if __name__ == "__main__":
    main()
