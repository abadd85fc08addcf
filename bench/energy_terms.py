"""Bench: what each term of the energy contributes, and whether a finer warp map would add to it.

The bundled model's energy is MLP + s · warp (5 × 5 map after the last block), plus the frame
term for models that have one. On random view pairs of a render cache it prints pairwise top-1
Acc@15 / Acc@30 (argmax over the 4,608-rotation level-2 grid) by baseline band for

- each term alone, and the MLP plus the warp term at c × its trained scale s (plus the frame
  term, where there is one);
- the full energy plus α × a 10 × 10 warp term on the *frozen* trunk map (block 10, 112
  channels, unit columns), no training: if finer, generic features matched better, this would
  already show it for small baselines.

    python bench/energy_terms.py --data cache/val --pairs 600
"""

from __future__ import annotations

import argparse
import math

import torch
import torch.nn.functional as F

from relpose_cli.eval.metrics import accuracy_row, baseline_bands
from relpose_cli.geometry.rotations import geodesic_distance, rotation_angle
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.model.warp import warp_matrix
from relpose_cli.model.weights import load_model
from relpose_cli.train.data import load_render_cache, to_network_input


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="cache/val", help="render cache (validation by default)")
    ap.add_argument("--pairs", type=int, default=600)
    ap.add_argument("--weights", default=None, help="checkpoint (default: bundled)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.weights).eval()
    if not model.config.warp:
        raise SystemExit("this bench needs a model with the warp term")
    bank = load_render_cache(args.data)
    pairs = bank.random_pairs(args.pairs, args.seed)
    ids = sorted({v for p in pairs for v in p})
    row = {v: k for k, v in enumerate(ids)}
    grid = healpix_grid(2)
    errors: dict[str, list[float]] = {}
    baselines = []
    with torch.no_grad():
        trunk = model.backbone.trunk(to_network_input(bank.images[ids], model.image_size))
        feats = model.features_from_map(model.backbone.tail(trunk))
        fine = F.normalize(trunk.flatten(2), dim=1)  # (n, 112, 100)
        query = model.query_embedding(grid)
        w10 = warp_matrix(grid, 10).flatten(1)
        for a, b in pairs:
            i, j = row[a], row[b]
            R = bank.R[b] @ bank.R[a].T
            baselines.append(math.degrees(float(rotation_angle(R))))
            terms = model.energy_terms(
                model.pair_embedding(feats[i][None], feats[j][None]), query
            )
            mlp, warp = terms["mlp"][0], terms["warp"][0]
            frame = terms["frame"][0] if "frame" in terms else torch.zeros_like(mlp)
            plus = " + frame" if "frame" in terms else ""
            fine_warp = w10 @ (fine[i].T @ fine[j]).flatten()
            energies = {"MLP alone": mlp, "warp alone": warp}
            if "frame" in terms:
                energies["frame alone"] = frame
                energies["MLP + warp (no frame)"] = mlp + warp
            for c in (0.5, 0.75, 1.0, 1.25):
                name = f"MLP + {c} x warp{plus}" + (" (the model)" if c == 1.0 else "")
                energies[name] = mlp + c * warp + frame
            for alpha in (5, 10, 20):
                energies[f"model + {alpha} x 10x10 frozen warp"] = (
                    mlp + warp + frame + alpha * fine_warp
                )
            for name, e in energies.items():
                err = math.degrees(float(geodesic_distance(grid[e.argmax()], R)))
                errors.setdefault(name, []).append(err)
    bands = baseline_bands(baselines)
    counts = ", ".join(f"{label}: {int(m.sum())}" for label, m in bands)
    print(f"{args.pairs} pairs of {args.data}; baseline bands {counts}")
    print("| energy | Acc@15 | Acc@30 | " + " | ".join(f"Acc@30 {label}" for label, _ in bands)
          + " |")
    print("|---|---|---|" + "---|" * len(bands))
    for name, errs in errors.items():
        print(f"| {name} | " + " | ".join(f"{x:.3f}" for x in accuracy_row(errs, baselines))
              + " |")


if __name__ == "__main__":
    main()
