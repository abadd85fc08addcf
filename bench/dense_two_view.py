"""Bench: relative rotations from the trained dense descriptors' matches by two-view geometry.

The "fit the dense matches directly" variant of issue 17: for random ordered view pairs of the
held-out test cache of `bench/descriptor_matching.py`, mutual nearest neighbours between the two
crops' 20 x 20 descriptor cells (cell centres as pixels) go into OpenCV's essential-matrix RANSAC
with the crops' true intrinsics (an upper bound: `relpose solve` does not know them) and
`recoverPose`. It prints top-1 Acc@15 / Acc@30 by baseline band for
- the bundled model (argmax over the same HEALPix grid as `bench/epipolar_pairs.py`),
- the two-view estimate wherever RANSAC keeps at least `--min-inliers` matches (the rest count
  as failures), and the share of pairs where it does,
- the combination: the two-view estimate where it has the inliers, else the model.

    python bench/dense_two_view.py --test cache/dense_test \
        --head cache/dense_train/descriptor_head.pt --pairs 300
"""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

import cv2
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
from relpose_cli.model.dense_votes import cell_pixels, mutual_matches
from relpose_cli.model.descriptors import hypercolumn


def two_view_rotation(p_i: np.ndarray, p_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray,
                      threshold: float) -> tuple[np.ndarray | None, int]:
    """R_j_from_i from matches (K, 2) x2 by essential-matrix RANSAC, and its inlier count."""
    if len(p_i) < 8:
        return None, 0
    # normalise each view with its own intrinsics, then one identity camera for both
    n_i = cv2.undistortPoints(p_i.reshape(-1, 1, 2).astype(np.float64), K_i, None)
    n_j = cv2.undistortPoints(p_j.reshape(-1, 1, 2).astype(np.float64), K_j, None)
    f = 0.5 * (K_i[0, 0] + K_j[0, 0])
    try:
        E, mask = cv2.findEssentialMat(n_i, n_j, np.eye(3), cv2.RANSAC, 0.999, threshold / f)
    except cv2.error:  # degenerate samples (e.g. all matches on a line) fail the polynomial solve
        return None, 0
    if E is None or E.shape != (3, 3):
        return None, 0
    inliers, R, _, _ = cv2.recoverPose(E, n_i, n_j, np.eye(3), mask=mask)
    return R, int(inliers)


def epipolar_votes(p_i: np.ndarray, p_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray,
                   grid: torch.Tensor, distance: float, threshold: float) -> torch.Tensor:
    """Matches (K, 2) x2 consistent with each grid rotation (Q,), object-facing cameras.

    With both cameras at t = (0, 0, d) looking at the object, a candidate R_j_from_i fixes the
    relative translation too (t_rel = (I - R) t), so E(R) = [t_rel]x R and every match votes
    for the rotations whose Sampson distance it is within `threshold` pixels of.
    """
    R = grid.double()
    t = torch.tensor([0.0, 0.0, distance], dtype=torch.float64)
    t_rel = t - R @ t  # (Q, 3)
    tx = torch.zeros(len(R), 3, 3, dtype=torch.float64)
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t_rel[:, 2], t_rel[:, 1], -t_rel[:, 0]
    tx = tx - tx.transpose(1, 2)
    Ki, Kj = torch.from_numpy(K_i), torch.from_numpy(K_j)
    F = torch.linalg.inv(Kj).T @ (tx @ R) @ torch.linalg.inv(Ki)  # (Q, 3, 3)
    x1 = torch.cat([torch.from_numpy(p_i), torch.ones(len(p_i), 1, dtype=torch.float64)], 1)
    x2 = torch.cat([torch.from_numpy(p_j), torch.ones(len(p_j), 1, dtype=torch.float64)], 1)
    Fx1 = torch.einsum("qab,kb->qka", F, x1)
    Ftx2 = torch.einsum("qba,kb->qka", F, x2)
    num = torch.einsum("ka,qka->qk", x2, Fx1) ** 2
    den = Fx1[..., 0] ** 2 + Fx1[..., 1] ** 2 + Ftx2[..., 0] ** 2 + Ftx2[..., 1] ** 2
    return (num / den.clamp(min=1e-12) < threshold**2).sum(1).double()


def _angle(R: torch.Tensor) -> float:
    return math.degrees(float(rotation_angle(R)))


def main() -> None:
    ap = pair_bench_parser(__doc__.splitlines()[0], 300)
    ap.add_argument("--min-inliers", type=int, default=15)
    ap.add_argument("--threshold", type=float, default=4.0, help="RANSAC threshold (pixels)")
    ap.add_argument("--vote-weight", type=float, default=1.0,
                    help="matches worth one nat of the model's energy in 'votes + model'")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    seqs, model, backbone, head = load_pair_bench(args.test, args.head)
    grid = healpix_grid(args.level).float()
    errs: dict[str, list[float]] = {"bundled model": [], "dense two-view": [], "combined": [],
                                    "epipolar votes": [], "votes + model": []}
    used, baselines, start = 0, [], time.time()
    with torch.no_grad():
        for x, cam_i, cam_j in random_pairs(seqs, args.pairs, rng):
            feats = model.encode(x)
            energy = model.energies(feats[:1], feats[1:], grid)[0].double()
            best = grid[int(energy.argmax())].double()
            desc = head(hypercolumn(backbone, x))
            cells = desc.shape[-1]
            src, dst = mutual_matches(desc[0].flatten(1), desc[1].flatten(1))
            p_i, p_j = (cell_pixels(m, cells).double().numpy() for m in (src, dst))
            R2, inliers = two_view_rotation(p_i, p_j, cam_i.K, cam_j.K, args.threshold)
            d = float(np.linalg.norm(cam_i.t))
            votes = epipolar_votes(p_i, p_j, cam_i.K, cam_j.K, grid, d, args.threshold)
            R_true = torch.from_numpy(cam_j.R @ cam_i.R.T)
            errs["epipolar votes"].append(_angle(grid[int(votes.argmax())].double() @ R_true.T))
            mixed = votes + args.vote_weight * (energy - energy.max())
            errs["votes + model"].append(_angle(grid[int(mixed.argmax())].double() @ R_true.T))
            baselines.append(_angle(R_true))
            ok = R2 is not None and inliers >= args.min_inliers
            used += ok
            e_model = _angle(best @ R_true.T)
            e_geo = _angle(torch.from_numpy(R2) @ R_true.T) if ok else 180.0
            errs["bundled model"].append(e_model)
            errs["dense two-view"].append(e_geo)
            errs["combined"].append(e_geo if ok else e_model)
    print(f"{args.pairs} pairs in {time.time() - start:.0f} s; two-view estimate kept for "
          f"{used} ({used / args.pairs:.0%}, >= {args.min_inliers} inliers at "
          f"{args.threshold:g} px); load average {os.getloadavg()[0]:.2f}\n")
    print("| rotation from | Acc@15 | Acc@30 | Acc@30 0–45° | 45–90° | 90–180° |")
    print("|---|---|---|---|---|---|")
    b = torch.tensor(baselines)
    for name, e in errs.items():
        print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in accuracy_row(torch.tensor(e), b))
              + " |")


if __name__ == "__main__":
    main()
