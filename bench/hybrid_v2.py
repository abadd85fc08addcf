"""Bench: hybrid v2 (`relpose solve`'s default geometry) against COLMAP and the learned model.

For each N and draw of a posed photo set (uniform frames, then seeded random draws), on a
temporary folder of symlinks (with the set's masks/ or bboxes.json when it has them):
- COLMAP incremental / COLMAP global: the plain pycolmap pipeline (`eval/colmap_baseline.py`:
  whole images, one camera per image, SIFT, exhaustive matching, the incremental or the global
  mapper); images it does not register get the identity (the paper's rule);
- geometry only: our reconstruction (`inference/colmap_engine.py`: one shared camera, features
  where `folder.keypoint_region` says, global mapper), identity for the rest (`--geometry only`);
- learned alone: `estimate_rotations` (`--geometry off`);
- hybrid v2: our reconstruction's cameras kept where it registered at least MIN_REGISTERED
  images, the learned energies placing the rest (`--geometry auto`, the default).
Acc@15 / Acc@30 over all ordered pairs against cameras_gt.json, the registered shares and the
seconds. With --reference colmap (sets without cameras, e.g. the CO3D frames), the reference is
the plain incremental COLMAP pipeline on all frames of the set, and only the frames it registers
are sampled (nothing is scored when it registers fewer than 3).

    python bench/hybrid_v2.py ../shared/photos/posed/gold_cape --ns 3,5,10,20 --draws 3
    python bench/hybrid_v2.py ../shared/photos/co3d_subset/*/* --reference colmap --ns 3,5,10
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import cell_arguments, cells, linked, machine_load, subset_photo_set  # noqa: E402

from relpose_cli.data.folder import (  # noqa: E402
    keypoint_region,
    load_crops,
)
from relpose_cli.data.images import to_tensor  # noqa: E402
from relpose_cli.eval.colmap_baseline import run_colmap_mappers  # noqa: E402
from relpose_cli.inference.colmap_engine import reconstruct  # noqa: E402
from relpose_cli.inference.pipeline import (  # noqa: E402
    colmap_hybrid_rotations,
    colmap_only_rotations,
    estimate_rotations,
    pairwise_accuracy,
)
from relpose_cli.model.weights import load_model  # noqa: E402

METHODS = ("COLMAP incremental", "COLMAP global", "geometry only", "learned alone", "hybrid v2")
PLAIN = {"COLMAP incremental": "incremental", "COLMAP global": "global"}


def plain_colmap(paths: list[Path], seed: int = 0) -> dict[str, tuple[np.ndarray, float]]:
    """{mapper: (rotations (identity where unregistered), registered share)} of the plain
    pipeline, both mappers on one extraction and matching."""
    with tempfile.TemporaryDirectory(prefix="relpose-plain-") as tmp:
        images = Path(tmp) / "images"
        names = linked(paths, images)
        regs = run_colmap_mappers(images, Path(tmp), names, seed, tuple(PLAIN.values()))
    out = {}
    for mapper, reg in regs.items():
        R = np.tile(np.eye(3), (len(paths), 1, 1))
        for k, name in enumerate(names):
            if name in reg:
                R[k] = reg[name]
        out[mapper] = (R, sum(n in reg for n in names) / len(names))
    return out


def geometry_scores(rotations: dict[int, np.ndarray], R_gt: np.ndarray
                    ) -> tuple[float, float | None]:
    """Acc@30 of a reconstruction's {index: R} over all ordered pairs (identity where
    unregistered, the paper's rule) and over the pairs of registered images (None below 2)."""
    R = np.tile(np.eye(3), (len(R_gt), 1, 1))
    for k, r in rotations.items():
        R[k] = r
    keys = sorted(rotations)
    among = (pairwise_accuracy(np.stack([rotations[k] for k in keys]), R_gt[keys])[30.0]
             if len(keys) >= 2 else None)
    return pairwise_accuracy(R, R_gt)[30.0], among


def run_draw(src, idx, model) -> dict:
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="relpose-hybrid-v2-") as tmp:
        ps = subset_photo_set(src, idx, Path(tmp) / "set")
        crops = load_crops(ps, model.image_size)
        images = to_tensor([c.image for c in crops])
        R_gt = np.stack([ps.gt[n].R for n in ps.names])
        t = time.perf_counter()
        plain = plain_colmap(ps.paths)
        out["s plain"] = time.perf_counter() - t
        for name, mapper in PLAIN.items():
            R, share = plain[mapper]
            out[name], out[f"reg {name}"] = pairwise_accuracy(R, R_gt), share
        t0 = time.perf_counter()
        boxes, masks = keypoint_region(ps)  # as `relpose solve` (no EXIF focal here)
        recon = reconstruct(ps.paths, ps.sizes, boxes, ps.orientations, masks=masks)
        t1 = time.perf_counter()
        with torch.no_grad():
            learned = estimate_rotations(model, images).rotations.numpy()
            t2 = time.perf_counter()
            checked = colmap_hybrid_rotations(model, images, recon)
            hybrid = checked.rotations.numpy()
            t3 = time.perf_counter()
    only = colmap_only_rotations(recon, len(idx)).rotations.numpy()
    out.update({"geometry only": pairwise_accuracy(only, R_gt),
                "learned alone": pairwise_accuracy(learned, R_gt),
                "hybrid v2": pairwise_accuracy(hybrid, R_gt),
                "reg geometry only": len(recon.rotations) / len(idx), "focal": recon.focal,
                "contradicted": checked.settings.get("colmap_contradicted", []),
                "colmap used": checked.settings.get("colmap_used"),
                "view-graph focal": recon.calibrated_focal,
                "s geometry only": t1 - t0, "s learned": t2 - t1, "s hybrid": t3 - t2})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cell_arguments(ap, "3,5,10,20", 3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", type=Path, nargs="+",
                    help="reprint the tables from --jsonl files instead of running")
    args = ap.parse_args()
    if args.report:
        report(args.report)
        return
    torch.set_num_threads(2)
    model = load_model(None)
    print(machine_load() + "\n")
    print("| set | N | draw | " + " | ".join(f"{m} Acc@15 / 30" for m in METHODS)
          + " | registered inc / glob / ours | focal | s plain COLMAP / ours / learned / hybrid |")
    print("|---|---|---|" + "---|" * (len(METHODS) + 3))
    rows = []
    for label_set, n, label, src, idx in cells(args.folders, args.ns, args.draws, args.seed,
                                               args.reference):
        r = run_draw(src, idx, model)
        rows.append((label_set, n, r))
        if args.jsonl:
            with args.jsonl.open("a") as fh:
                fh.write(json.dumps({"set": label_set, "n": n, "draw": label, **{
                    k: ({str(t): a for t, a in v.items()} if isinstance(v, dict)
                        else v) for k, v in r.items()}}) + "\n")
        focal = f"{r['focal']:.0f}" if r["focal"] else "–"
        print(f"| {label_set} | {n} | {label} | " + " | ".join(
            f"{100 * r[m][15.0]:.1f} / {100 * r[m][30.0]:.1f}" for m in METHODS)
            + f" | {r['reg COLMAP incremental']:.2f} / {r['reg COLMAP global']:.2f}"
            f" / {r['reg geometry only']:.2f} | {focal} | "
            f"{r['s plain']:.1f} / "
            f"{r['s geometry only']:.1f} / {r['s learned']:.1f} / "
            f"{r['s hybrid']:.1f} |", flush=True)
    summarise(rows)


def report(files: list[Path]) -> None:
    """The per-draw and summary tables from --jsonl rows (Acc@15 / Acc@30 %)."""
    rows = []
    print("| set | N | draw | " + " | ".join(METHODS) + " | registered inc / glob / ours |")
    print("|---|---|---|" + "---|" * (len(METHODS) + 1))
    for path in files:
        for line in path.read_text().splitlines():
            d = json.loads(line)
            r = {k: ({float(t): a for t, a in v.items()} if isinstance(v, dict) else v)
                 for k, v in d.items()}
            rows.append((d["set"], d["n"], r))
            print(f"| {d['set']} | {d['n']} | {d['draw']} | " + " | ".join(
                f"{100 * r[m][15.0]:.1f} / {100 * r[m][30.0]:.1f}" for m in METHODS)
                + f" | {r['reg COLMAP incremental']:.2f} / {r['reg COLMAP global']:.2f} / "
                f"{r['reg geometry only']:.2f} |")
    summarise(rows)


def summarise(rows: list[tuple[str, int, dict]]) -> None:
    """Mean Acc@30 per set and N, and the two acceptance checks cell by cell."""
    print("\nmean Acc@30 (%) over draws:\n")
    print("| set | N | draws | " + " | ".join(METHODS) + " |")
    print("|---|---|---|" + "---|" * len(METHODS))
    for key in sorted({(s, n) for s, n, _ in rows}):
        sel = [r for s, n, r in rows if (s, n) == key]
        print(f"| {key[0]} | {key[1]} | {len(sel)} | " + " | ".join(
            f"{np.mean([100 * r[m][30.0] for r in sel]):.1f}" for m in METHODS) + " |")
    vs_learned = [100 * (r["hybrid v2"][30.0] - r["learned alone"][30.0]) for _, _, r in rows]
    dense = []  # cells where a plain COLMAP registers >= 80 %: hybrid − that COLMAP
    for _, _, r in rows:
        for m in PLAIN:
            if r[f"reg {m}"] >= 0.8:
                dense.append(100 * (r["hybrid v2"][30.0] - r[m][30.0]))
    print(f"\nhybrid v2 − learned alone, Acc@30 points over {len(vs_learned)} cells: "
          f"min {min(vs_learned):+.1f}, cells below −2: {sum(v < -2 for v in vs_learned)}")
    if dense:
        print(f"hybrid v2 − COLMAP where it registers ≥ 80 % ({len(dense)} cell-mappers): "
              f"min {min(dense):+.1f}, below −2: {sum(v < -2 for v in dense)}")
    else:
        print("no cell where plain COLMAP registers ≥ 80 % of the images")


if __name__ == "__main__":
    main()
