"""Test-time shifts: features averaged over shifted copies of each crop, against one crop.

    python bench/test_time_shifts.py --cache cache/d17_test --pairs 600 \
        --photos ../shared/photos/posed/gold_cape --ns 5,10,20 --draws 8

1. Render pairs (`--cache`): pairwise top-1 over the 36,864-rotation grid, as
   bench/checkpoints_by_band.py, once per `--shifts` value (0 = one crop, as trained).
2. A posed photo set (`--photos`: images/, masks/, cameras_gt.json): for N photos (uniform and
   seeded random draws, `data.sampling.draws`) with their mask boxes, the learned joint solve
   (coordinate ascent, `--geometry off`) from the same crops with each shift; Acc@15 / Acc@30
   over ordered pairs against the ground truth, per draw and as means.

The shift is `inference.pairwise.encode_images(shift=...)`: the TEST_SHIFTS moves (none, and one
step right, left, down, up) of `shift` of the crop side, the mean colour shifted in.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from checkpoints_by_band import band_lines  # noqa: E402

from relpose_cli.data.folder import load_crops, load_photo_set  # noqa: E402
from relpose_cli.data.images import to_tensor  # noqa: E402
from relpose_cli.data.sampling import draws  # noqa: E402
from relpose_cli.geometry.so3_grid import healpix_grid  # noqa: E402
from relpose_cli.inference.pairwise import ModelScorer, compute_table, encode_images  # noqa: E402
from relpose_cli.inference.pipeline import FAST_TABLE, pairwise_accuracy, solve_on  # noqa: E402
from relpose_cli.model.weights import load_model  # noqa: E402
from relpose_cli.train.data import load_render_cache  # noqa: E402
from relpose_cli.train.trainer import evaluate_pairs  # noqa: E402


def render_pairs(model, cache: str, pairs: int, shifts: list[float]) -> None:
    """Part 1: one table row per shift on the same random pairs of a render cache."""
    grid = healpix_grid(3)
    bank = load_render_cache(cache)
    print(f"\n{cache}: {pairs} pairs (seed 0)\n")
    for k, shift in enumerate(shifts):
        with torch.no_grad():
            m = evaluate_pairs(model, bank, pairs, grid, seed=0, per_pair=True, shift=shift)
        print("\n".join(band_lines(m, {"shift": f"{shift:g}"}, k == 0)), flush=True)

def photo_solves(model, folder: Path, ns: list[int], n_draws: int, shifts: list[float]) -> None:
    """Part 2: learned joint solves of N photos of a posed set, the same crops per shift."""
    photos = load_photo_set(folder, masks=folder / "masks")
    if photos.gt is None:
        raise SystemExit(f"{folder} has no cameras_gt.json")
    crops = load_crops(photos, model.image_size)
    print(f"\n{folder.name}: learned joint solve (coordinate ascent), mask boxes; "
          "Acc@15 / Acc@30 (%) per shift\n")
    print("| N | draw | " + " | ".join(f"shift {s:g}" for s in shifts) + " |")
    print("|---|---|" + "---|" * len(shifts))
    means: dict[tuple[int, float], list[float]] = {}
    for n in ns:
        for label, idx in draws(len(photos), n, n_draws, 0):
            images = to_tensor([crops[int(k)].image for k in idx])
            R_gt = np.stack([photos.gt[photos.names[int(k)]].R for k in idx])
            cells = []
            for shift in shifts:
                with torch.no_grad():
                    feats = encode_images(model, images, shift=shift)
                    table = compute_table(model, feats, **FAST_TABLE)
                acc = pairwise_accuracy(solve_on(ModelScorer(model, feats, table)).rotations
                                        .numpy(), R_gt)
                means.setdefault((n, shift), []).append(100 * acc[30.0])
                cells.append(f"{100 * acc[15.0]:.1f} / {100 * acc[30.0]:.1f}")
            print(f"| {n} | {label} | " + " | ".join(cells) + " |", flush=True)
    print("\nmean Acc@30 (%) over the draws:\n")
    print("| N | draws | " + " | ".join(f"shift {s:g}" for s in shifts) + " |")
    print("|---|---|" + "---|" * len(shifts))
    for n in ns:
        vals = [float(np.mean(means[(n, s)])) for s in shifts]
        print(f"| {n} | {len(means[(n, shifts[0])])} | "
              + " | ".join(f"{v:.1f}" for v in vals) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", help="render cache folder (part 1)")
    ap.add_argument("--pairs", type=int, default=600)
    ap.add_argument("--photos", type=Path, help="posed photo set (part 2)")
    ap.add_argument("--ns", default="5,10,20")
    ap.add_argument("--draws", type=int, default=8, help="random draws besides uniform")
    ap.add_argument("--shifts", default="0,0.08", help="comma-separated fractions of the side")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if not args.cache and not args.photos:
        ap.error("give --cache, --photos or both")
    torch.set_num_threads(args.threads)
    shifts = [float(s) for s in args.shifts.split(",")]
    model = load_model(None)
    model.eval()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    if args.cache:
        render_pairs(model, args.cache, args.pairs, shifts)
    if args.photos:
        photo_solves(model, args.photos, [int(v) for v in args.ns.split(",")], args.draws,
                     shifts)


if __name__ == "__main__":
    main()
