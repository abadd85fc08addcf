"""Several checkpoints on the same view pairs of one render cache: pairwise top-1 by baseline band.

    python bench/checkpoints_by_band.py cache/d17_test --weights bundled runs/a/best.pt \
        runs/b/best.pt --pairs 600

Pairwise top-1 as in bench/model_card.py (argmax over the 36,864-rotation grid, the same random
pairs for every checkpoint); "bundled" stands for the bundled model. One table row per
checkpoint: Acc@15 / Acc@30 over all pairs, Acc@30 per band of the true relative rotation, the
median error and the mean NLL of the ground truth's grid cell. `--shift 0 0.08` adds rows
with the features averaged over test-time shifts of each crop (`encode_images(shift=...)`).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_card import by_baseline  # noqa: E402

from relpose_cli.geometry.so3_grid import healpix_grid  # noqa: E402
from relpose_cli.model.weights import load_model  # noqa: E402
from relpose_cli.train.data import cache_trunk, load_render_cache  # noqa: E402
from relpose_cli.train.trainer import evaluate_pairs  # noqa: E402


def band_lines(m: dict, keys: dict[str, str], header: bool) -> list[str]:
    """Markdown lines of one `evaluate_pairs(..., per_pair=True)` result: Acc@15 / Acc@30, Acc@30
    per baseline band, median error and NLL after the `keys` columns (name -> value); with the
    table's header first when `header`."""
    bands = by_baseline(m["errors"], m["baselines"])
    lines = []
    if header:
        lines.append("| " + " | ".join(keys) + " | Acc@15 | Acc@30 | "
                     + " | ".join(f"Acc@30 {b}" for b in bands) + " | median error | NLL |")
        lines.append("|---" * (len(keys) + 2 + len(bands) + 2) + "|")
    cells = " | ".join(f"{bands[b]['acc30']:.3f}" for b in bands)
    lines.append("| " + " | ".join(keys.values()) + f" | {m['acc15']:.3f} | {m['acc30']:.3f} | "
                 f"{cells} | {m['median_err']:.0f}° | {m['nll']:.2f} |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="render cache folder")
    ap.add_argument("--weights", nargs="+", default=["bundled"])
    ap.add_argument("--pairs", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--shift", type=float, nargs="+", default=[0.0],
                    help="test-time shifts (fraction of the crop side; 0 = one crop, as trained), "
                    "one row per value and checkpoint")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    grid = healpix_grid(3)
    print(f"{args.data}: {args.pairs} pairs (seed {args.seed}); load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs\n")
    first = True
    for w in args.weights:
        model = load_model(None if w == "bundled" else w)
        bank = load_render_cache(args.data)
        with torch.no_grad():
            cache_trunk(bank, model.backbone.trunk, model.image_size)
            for shift in args.shift:
                m = evaluate_pairs(model, bank, args.pairs, grid, seed=args.seed,
                                   per_pair=True, shift=shift)
                keys = {"checkpoint": w, "test-time shift": f"{shift:g}"}
                print("\n".join(band_lines(m, keys, first)), flush=True)
                first = False

if __name__ == "__main__":
    main()
