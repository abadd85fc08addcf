"""Bench: do the model's errors on wide baselines come from not knowing which way is up?

Two measurements on our renders, whose object frame has +Z up:

- for the pairwise argmax (level-2 grid) on random validation pairs, by baseline band, the
  angle between where the true and the predicted rotation carry image i's object up axis
  ("up error"), for all pairs and for the failures (error ≥ 30°);
- a linear probe (ridge) from the model's per-image features to the object's up axis in camera
  coordinates, fitted on training crops and scored on validation crops: how much the features
  encode a view's orientation at all.

    python bench/orientation.py --train cache/train4 --val cache/val
"""

from __future__ import annotations

import argparse
import math

import torch
import torch.nn.functional as F

from relpose_cli.eval.metrics import baseline_bands
from relpose_cli.geometry.rotations import geodesic_distance, rotation_angle
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference.pairwise import encode_images
from relpose_cli.model.weights import load_model
from relpose_cli.train.data import load_render_cache, to_network_input

UP = torch.tensor([0.0, 0.0, 1.0])


def angle_deg(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.acos((F.normalize(u, dim=-1) * v).sum(-1).clamp(-1, 1)))


def encode_all(model, images: torch.Tensor) -> torch.Tensor:
    """(M, S, S, 3) uint8 crops -> (M, D) features."""
    return encode_images(model, to_network_input(images, model.image_size), batch=128)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", default="cache/train4", help="render cache the probe is fitted on")
    ap.add_argument("--train-sequences", type=int, default=500)
    ap.add_argument("--val", default="cache/val", help="render cache of validation objects")
    ap.add_argument("--pairs", type=int, default=600)
    ap.add_argument("--weights", default=None, help="checkpoint (default: bundled)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.weights).eval()
    val = load_render_cache(args.val)
    feats = encode_all(model, val.images)
    grid = healpix_grid(2)
    query = model.query_embedding(grid)

    rows = []  # (baseline, error, up error) in degrees
    with torch.no_grad():
        for a, b in val.random_pairs(args.pairs, args.seed):
            R = val.R[b] @ val.R[a].T
            e = model.score(model.pair_embedding(feats[a][None], feats[b][None]), query)[0]
            pred = grid[e.argmax()]
            up_a = val.R[a] @ UP
            rows.append((
                math.degrees(float(rotation_angle(R))),
                math.degrees(float(geodesic_distance(pred, R))),
                float(angle_deg(pred @ up_a, R @ up_a)),
            ))
    t = torch.tensor(rows)
    print(f"{args.pairs} pairs of {args.val}, level-2 argmax; up error = angle between where the "
          "true and predicted rotations carry image i's up axis")
    print("| baseline | pairs | Acc@30 | median up error | up error < 15° | failures "
          "| failures with up error > 30° |")
    print("|---|---|---|---|---|---|---|")
    for label, mask in baseline_bands(t[:, 0]):
        s = t[mask]
        fail = s[s[:, 1] >= 30]
        print(f"| {label} | {len(s)} | {float((s[:, 1] < 30).float().mean()):.3f} "
              f"| {float(s[:, 2].median()):.1f}° "
              f"| {float((s[:, 2] < 15).float().mean()):.2f} | {len(fail)} "
              f"| {float((fail[:, 2] > 30).float().mean()):.2f} |")

    train = load_render_cache(args.train, args.train_sequences)
    X_train = encode_all(model, train.images)
    up_train, up_val = train.R @ UP, val.R @ UP  # the object's up axis in camera coordinates
    c = model.backbone.out_channels
    print(f"\nridge probe: features -> up axis, fitted on {len(X_train)} crops of {args.train}, "
          f"scored on {len(feats)} crops of {args.val}")
    print("| features | λ | median error | < 15° | < 30° |")
    print("|---|---|---|---|---|")
    rows = [("constant (mean training up axis)", "-", angle_deg(up_train.mean(0), up_val))]
    for name, cols in (("pooled", slice(0, c)), ("pooled + spatial", slice(None))):
        X, mu = X_train[:, cols], X_train[:, cols].mean(0)
        y_mean = up_train.mean(0)
        for lam in (1.0, 100.0, 10000.0):
            gram = (X - mu).T @ (X - mu) + lam * torch.eye(X.shape[1])
            W = torch.linalg.solve(gram, (X - mu).T @ (up_train - y_mean))
            pred = (feats[:, cols] - mu) @ W + y_mean
            rows.append((name, f"{lam:g}", angle_deg(pred, up_val)))
    for name, lam, err in rows:
        share = [float((err < lim).float().mean()) for lim in (15, 30)]
        print(f"| {name} | {lam} | {float(err.median()):.1f}° | {share[0]:.2f} | {share[1]:.2f} |")


if __name__ == "__main__":
    main()
