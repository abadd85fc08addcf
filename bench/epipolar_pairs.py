"""Bench: the epipolar energy with trained descriptors against the bundled model, pair by pair.

On random ordered view pairs of the held-out test cache of `bench/descriptor_matching.py`
(rendered with depth, so each crop's camera is known), it scores the rotations of a HEALPix grid
with
- the bundled model's energy (its MLP + warp terms),
- the epipolar energy (`model/epipolar.py`) of the trained descriptor head, with the crops'
  true normalised focal length (an upper bound: `relpose solve` does not know it),
- and their sums with each weight of `--weights` on the epipolar term (choose it on training
  objects: `--test cache/dense_train`),
and prints the top-1 Acc@15 / Acc@30 of each by baseline band. HEALPix level 1 (576 rotations;
the nearest is up to about 20° from a given rotation, so Acc@15 is capped) keeps the epipolar
term affordable on a CPU; the bundled model is scored on the same grid, so the comparison is
fair but coarse.

    python bench/epipolar_pairs.py --test cache/dense_test \
        --head cache/dense_train/descriptor_head.pt --pairs 300 --weights 5,20,50
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from descriptor_matching import (  # noqa: E402  (what the pair benches share)
    load_pair_bench,
    pair_bench_parser,
    random_pairs,
)

from relpose_cli.eval.metrics import accuracy_row
from relpose_cli.geometry.rotations import rotation_angle
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.model.descriptors import hypercolumn
from relpose_cli.model.epipolar import epipolar_energy


def main() -> None:
    ap = pair_bench_parser(__doc__.splitlines()[0], 150)
    ap.add_argument("--weights", default="20", help="comma-separated epipolar weights")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    seqs, model, backbone, head = load_pair_bench(args.test, args.head)
    grid = healpix_grid(args.level).float()
    weights = [float(w) for w in args.weights.split(",")]
    rows: dict[str, list[float]] = {"bundled model": [], "epipolar (trained descriptors)": []}
    rows.update({f"sum (weight {w:g})": [] for w in weights})
    baselines = []
    start = time.time()
    with torch.no_grad():
        for x, cam_i, cam_j in random_pairs(seqs, args.pairs, rng):
            feats = model.encode(x)
            e_model = model.energies(feats[:1], feats[1:], grid)[0]
            desc = head(hypercolumn(backbone, x))
            focal = float(np.mean([c.fx for c in (cam_i, cam_j)])) * 2 / x.shape[-1]
            e_epi = epipolar_energy(desc[:1], desc[1:], grid, focal)[0]
            R_true = torch.from_numpy(cam_j.R @ cam_i.R.T).float()
            baselines.append(float(rotation_angle(R_true.double())) * 180 / math.pi)
            energies = {"bundled model": e_model, "epipolar (trained descriptors)": e_epi}
            energies.update({f"sum (weight {w:g})": e_model + w * e_epi for w in weights})
            for name, e in energies.items():
                best = grid[int(e.argmax())]
                rows[name].append(float(rotation_angle((best @ R_true.T).double())) * 180
                                  / math.pi)
    print(f"{args.pairs} pairs in {time.time() - start:.0f} s, HEALPix level {args.level} "
          f"({len(grid)} rotations); load average {os.getloadavg()[0]:.2f}\n")
    print("| energy | Acc@15 | Acc@30 | Acc@30 0–45° | 45–90° | 90–180° |")
    print("|---|---|---|---|---|---|")
    b = torch.tensor(baselines)
    for name, errs in rows.items():
        vals = accuracy_row(torch.tensor(errs), b)
        print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")


if __name__ == "__main__":
    main()
