"""Bench: do the model's errors on wide baselines come from not knowing which way is up?

Three measurements on our renders, whose object frame has +Z up:

- for the pairwise argmax (level-2 grid) on random validation pairs, by baseline band, the
  angle between where the true and the predicted rotation carry image i's object up axis
  ("up error"), for all pairs and for the failures (error ≥ 30°), and how far the failures
  turn about the up axis (the twist of predicted·trueᵀ about it; 180° = the opposite side);
- an oracle: the same argmax after adding an up term κ (R u_i)·u_j built from the true (or
  noisy) up axes u of both images, the most that knowing which way is up could give;
- a linear probe (ridge) from the model's per-image features to the object's up axis in camera
  coordinates, fitted on training crops and scored on validation crops: how much the features
  encode a view's orientation at all; for models with the frame energy, also the frame head's
  third axis (the one `relpose train --up-weight` supervises with the up axis).

    python bench/orientation.py --train cache/train4 --val cache/val
"""

from __future__ import annotations

import argparse
import math

import torch
import torch.nn.functional as F

from relpose_cli.eval.metrics import accuracy_row, baseline_bands
from relpose_cli.geometry.rotations import (
    geodesic_distance,
    matrix_to_quaternion,
    rotation_angle,
)
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference.pairwise import encode_images
from relpose_cli.model.weights import load_model
from relpose_cli.train.data import load_render_cache, to_network_input
from relpose_cli.train.trainer import UP  # the renders' object up axis, +Z

KAPPAS = (3.0, 10.0, 30.0)  # weights of the oracle up term
NOISE = 0.25  # std of the Gaussian added to the unit up axes for the noisy oracle (~16° median)


def angle_deg(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.acos((F.normalize(u, dim=-1) * v).sum(-1).clamp(-1, 1)))


def twist_deg(delta: torch.Tensor, axis: torch.Tensor) -> float:
    """|Angle| of the twist of rotation `delta` about the unit `axis` (swing-twist split)."""
    w, *v = matrix_to_quaternion(delta).tolist()
    return abs(math.degrees(2 * math.atan2(float(torch.tensor(v) @ axis), w) + math.pi) % 360 - 180)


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
    up_cam = val.R @ UP
    gen = torch.Generator().manual_seed(args.seed)
    noisy_up = F.normalize(up_cam + NOISE * torch.randn(up_cam.shape, generator=gen), dim=-1)
    oracle = {(name, k): [] for name in ("exact", "noisy") for k in KAPPAS}  # errors, degrees
    with torch.no_grad():
        for a, b in val.random_pairs(args.pairs, args.seed):
            R = val.R[b] @ val.R[a].T
            e = model.score(model.pair_embedding(feats[a][None], feats[b][None]), query)[0]
            pred = grid[e.argmax()]
            up_a = up_cam[a]
            for name, ups in (("exact", up_cam), ("noisy", noisy_up)):
                agreement = (grid @ ups[a]) @ ups[b]  # (R u_a) · u_b for every candidate R
                for k in KAPPAS:
                    best = grid[(e + k * agreement).argmax()]
                    oracle[name, k].append(math.degrees(float(geodesic_distance(best, R))))
            rows.append((
                math.degrees(float(rotation_angle(R))),
                math.degrees(float(geodesic_distance(pred, R))),
                float(angle_deg(pred @ up_a, R @ up_a)),
                twist_deg(pred @ R.T, R @ up_a),
            ))
    t = torch.tensor(rows)
    print(f"{args.pairs} pairs of {args.val}, level-2 argmax; up error = angle between where the "
          "true and predicted rotations carry image i's up axis")
    print("| baseline | pairs | Acc@30 | median up error | up error < 15° | failures "
          "| failures with up error > 30° | failures' median turn about up "
          "| failures turned > 135° |")
    print("|---|---|---|---|---|---|---|---|---|")
    for label, mask in baseline_bands(t[:, 0]):
        s = t[mask]
        fail = s[s[:, 1] >= 30]
        print(f"| {label} | {len(s)} | {float((s[:, 1] < 30).float().mean()):.3f} "
              f"| {float(s[:, 2].median()):.1f}° "
              f"| {float((s[:, 2] < 15).float().mean()):.2f} | {len(fail)} "
              f"| {float((fail[:, 2] > 30).float().mean()):.2f} "
              f"| {float(fail[:, 3].median()):.0f}° "
              f"| {float((fail[:, 3] > 135).float().mean()):.2f} |")

    noise_deg = float(angle_deg(noisy_up, up_cam).median())
    print(f"\noracle up term: the model's energy + κ (R u_i)·u_j with the true up axes u, or with "
          f"noisy ones (median {noise_deg:.1f}° off): what knowing up would give at most")
    bands = baseline_bands(t[:, 0])
    print("| up axes | κ | Acc@15 | Acc@30 | "
          + " | ".join(f"Acc@30 {label}" for label, _ in bands) + " |")
    print("|---|---|---|---|" + "---|" * len(bands))
    table = [("none", 0.0, t[:, 1])] + [(n, k, torch.tensor(e)) for (n, k), e in oracle.items()]
    for name, k, err in table:
        print(f"| {name} | {k:g} | "
              + " | ".join(f"{x:.3f}" for x in accuracy_row(err, t[:, 0])) + " |")

    train = load_render_cache(args.train, args.train_sequences)
    X_train = encode_all(model, train.images)
    up_train, up_val = train.R @ UP, up_cam  # the object's up axis in camera coordinates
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
    if model.config.frame:  # the frame head's own third axis (supervised by --up-weight)
        with torch.no_grad():
            third = model.frame_axes(feats)[:, :, 2]
        rows.append(("frame head, third axis", "-", angle_deg(third, up_val)))
    for name, lam, err in rows:
        share = [float((err < lim).float().mean()) for lim in (15, 30)]
        print(f"| {name} | {lam} | {float(err.median()):.1f}° | {share[0]:.2f} | {share[1]:.2f} |")


if __name__ == "__main__":
    main()
