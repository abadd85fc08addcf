"""Bench: does scoring a pair both ways round, and mirrored, make top-1 more accurate?

Two symmetries hold exactly for the true relative rotation R = R_j_from_i:
- swap: image j to image i is Rᵀ;
- mirror: flipping both images left-right gives F R F, with F = diag(-1, 1, 1).
The model was trained with neither, so its four answers differ. This bench sums their
log-probabilities over the full 36,864-rotation grid and prints top-1 for each combination, on
the pairs `trainer.evaluate_pairs` uses (seeds 0, 1, ...).

    python bench/test_time_symmetry.py --data cache/val
"""

from __future__ import annotations

import argparse
import math

import torch

from relpose_cli.eval.metrics import accuracy_row, baseline_bands
from relpose_cli.geometry.rotations import geodesic_distance, rotation_angle
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.model.weights import load_model
from relpose_cli.train.data import load_render_cache, to_network_input

COMBINATIONS = {
    "as trained": ("plain",),
    "+ swapped": ("plain", "swap"),
    "+ mirrored": ("plain", "mirror"),
    "all four": ("plain", "swap", "mirror", "mirror+swap"),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="cache/val", help="render cache (validation by default)")
    ap.add_argument("--weights", default=None, help="checkpoint (default: bundled)")
    ap.add_argument("--pairs", type=int, default=300, help="pairs per seed")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.weights).eval()
    bank = load_render_cache(args.data)
    pairs = [p for s in range(args.seeds) for p in bank.random_pairs(args.pairs, s)]
    ids = sorted({v for p in pairs for v in p})
    row = {v: k for k, v in enumerate(ids)}
    grid = healpix_grid(3)
    F = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))
    grid_T = grid.transpose(-1, -2)
    # each variant: (mirrored images?, swapped order?, the grid as that variant sees it)
    variants = {
        "plain": (False, False, grid),
        "swap": (False, True, grid_T),
        "mirror": (True, False, F @ grid @ F),
        "mirror+swap": (True, True, F @ grid_T @ F),
    }
    errors: dict[str, list[float]] = {name: [] for name in COMBINATIONS}
    baselines = []
    with torch.no_grad():
        x = to_network_input(bank.images[ids], model.image_size)
        feats = {False: model.encode(x), True: model.encode(torch.flip(x, dims=[-1]))}
        queries = {k: model.query_embedding(g) for k, (_, _, g) in variants.items()}
        for a, b in pairs:
            i, j = row[a], row[b]
            R = bank.R[b] @ bank.R[a].T
            baselines.append(math.degrees(float(rotation_angle(R))))
            log_p = {}
            for k, (mirror, swap, _) in variants.items():
                f = feats[mirror]
                first, second = (j, i) if swap else (i, j)
                e = model.score(model.pair_embedding(f[first][None], f[second][None]), queries[k])
                log_p[k] = torch.log_softmax(e[0], 0)
            for name, used in COMBINATIONS.items():
                best = grid[sum(log_p[k] for k in used).argmax()]
                errors[name].append(math.degrees(float(geodesic_distance(best, R))))
    bands = baseline_bands(baselines)
    counts = ", ".join(f"{label}: {int(m.sum())}" for label, m in bands)
    print(f"{len(pairs)} pairs of {args.data}; baseline bands {counts}")
    print("| scored | Acc@15 | Acc@30 | " + " | ".join(f"Acc@30 {label}" for label, _ in bands)
          + " |")
    print("|---|---|---|" + "---|" * len(bands))
    for name, errs in errors.items():
        print(f"| {name} | " + " | ".join(f"{x:.3f}" for x in accuracy_row(errs, baselines))
              + " |")


if __name__ == "__main__":
    main()
