"""Bench: does a model fit its own training data, and how much of that carries to new objects?

Pairwise top-1 over the full 36,864-rotation grid, with the same pairs that validation during
training uses (`trainer.evaluate_pairs`, seeds 0, 1, ...), on each render cache given: e.g. the
model's training renders, new renders of its training objects, and validation objects.

    python bench/fit_gap.py --data cache/train3 cache/train4 cache/val
"""

from __future__ import annotations

import argparse

import torch

from relpose_cli.eval.metrics import accuracy_row
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.model.weights import load_model
from relpose_cli.train.data import load_render_cache
from relpose_cli.train.trainer import evaluate_pairs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="render caches to score")
    ap.add_argument("--weights", nargs="+", default=["bundled"],
                    help="checkpoints ('bundled' for the packaged model)")
    ap.add_argument("--pairs", type=int, default=300, help="pairs per seed")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    grid = healpix_grid(3)
    models = {w: load_model(None if w == "bundled" else w).eval() for w in args.weights}
    print(f"{args.pairs * args.seeds} pairs per cache, full grid")
    print("| model | cache | Acc@15 | Acc@30 | NLL | Acc@30 0-45° / 45-90° / 90-180° |")
    print("|---|---|---|---|---|---|")
    for data in args.data:
        bank = load_render_cache(data)
        for name, model in models.items():
            errors, baselines, nll = [], [], []
            with torch.no_grad():
                for seed in range(args.seeds):
                    r = evaluate_pairs(model, bank, args.pairs, grid, seed=seed, per_pair=True)
                    errors += r["errors"]
                    baselines += r["baselines"]
                    nll.append(r["nll"])
            acc15, acc30, *bands = accuracy_row(errors, baselines)
            print(f"| {name} | {data} | {acc15:.3f} | {acc30:.3f} | {sum(nll) / len(nll):.2f} "
                  "| " + " / ".join(f"{x:.3f}" for x in bands) + " |", flush=True)


if __name__ == "__main__":
    main()
