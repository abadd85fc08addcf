"""Bench: a silhouette-consistency energy term beside the model and the dense votes (issue 17).

Two object-facing cameras (camera i at the identity and distance 1, camera j under R_j_from_i
at distance rho; each crop's own intrinsics) define a pencil of epipolar planes around their
baseline. Every object point lies in one of those half-planes, so both silhouettes must cover
the same range of plane angles: its two ends are the frontier planes, tangent to the object and
seen as tangents in both views. The term is -weight x (|d_min| + |d_max|) / sigma, the two ends'
angle differences (radians), maximised over a few distance ratios rho (the views' distances are
unknown), on the convex hull of each mask (the ends of the range lie on it).

It needs masks (a render's depth here; `masks/` or GrabCut for photos) and gives two
constraints per pair where a rotation has three, so it can only help jointly or beside another
term. Rows, all on the same pairs / sequences of a depth cache (`synthetic.sequences --depth`):
pairwise top-1 over the level-2 grid by baseline band, and joint solves (coordinate ascent, fast
table) of whole sequences; then how well the ground truth itself satisfies the term.

    python bench/silhouette_term.py cache/d17_val --pairs 300 --sequences 32
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dense_votes import load_sequences, print_band_table  # noqa: E402

from relpose_cli.data.images import to_tensor  # noqa: E402
from relpose_cli.eval.metrics import relative_rotation_errors  # noqa: E402
from relpose_cli.geometry.rotations import rotation_angle  # noqa: E402
from relpose_cli.geometry.so3_grid import healpix_grid  # noqa: E402
from relpose_cli.inference.pipeline import dense_votes_for, estimate_rotations  # noqa: E402
from relpose_cli.model.weights import load_model  # noqa: E402

RATIOS = (0.8, 0.85, 0.9, 0.95, 1.0, 1.05, 1.1, 1.18, 1.25)  # true d_j / d_i: 0.87-1.15 (p5-p95)


def hull_rays(mask: np.ndarray, K: np.ndarray) -> Tensor:
    """Unit rays (H, 3) through the convex hull of a bool mask's pixel squares."""
    pts = cv2.findNonZero(mask.astype(np.uint8))
    if pts is None:
        return torch.zeros(0, 3)
    hull = cv2.convexHull(pts).reshape(-1, 2).astype(np.float32)
    corners = np.concatenate([hull + np.float32(o) for o in ((0, 0), (1, 0), (0, 1), (1, 1))])
    hull = cv2.convexHull(corners).reshape(-1, 2).astype(np.float64)
    rays = np.c_[hull, np.ones(len(hull))] @ np.linalg.inv(K).T
    return torch.from_numpy(rays / np.linalg.norm(rays, axis=1, keepdims=True)).float()


class SilhouetteTerm:
    """The term for every ordered pair of a set of masks; `terms` as `DenseVotes.terms`."""

    def __init__(self, masks, K: np.ndarray, weight: float = 0.5, sigma: float = 0.02,
                 ratios=RATIOS) -> None:
        self.rays = [hull_rays(m, k) for m, k in zip(masks, K, strict=True)]
        self.weight, self.sigma, self.ratios = weight, sigma, ratios

    def ends(self, i: int, j: int, R: Tensor, rho: float) -> tuple[Tensor, Tensor]:
        """(Q, 2) [min, max] plane angles of i's and j's silhouettes under R (Q, 3, 3)."""
        b = -rho * R[:, 2, :] - torch.tensor([0.0, 0.0, -1.0])  # C_j - C_i
        b = b / b.norm(dim=1, keepdim=True).clamp(min=1e-9)
        o = torch.tensor([0.0, 0.0, 1.0]) - b[:, 2:] * b  # towards the object, across b
        o = o / o.norm(dim=1, keepdim=True).clamp(min=1e-9)
        w = torch.cross(b, o, dim=1)
        ri, rj = self.rays[i], torch.einsum("qba,hb->qha", R, self.rays[j])  # R^T r
        ti = torch.atan2(w @ ri.T, o @ ri.T)
        tj = torch.atan2((rj * w[:, None]).sum(-1), (rj * o[:, None]).sum(-1))
        return (torch.stack([ti.amin(1), ti.amax(1)], 1),
                torch.stack([tj.amin(1), tj.amax(1)], 1))

    def residual(self, i: int, j: int, R: Tensor) -> Tensor:
        """(Q,) |d_min| + |d_max| at the best distance ratio."""
        best = None
        for rho in self.ratios:
            a, b = self.ends(i, j, R, rho)
            d = (a - b).abs().sum(1)
            best = d if best is None else torch.minimum(best, d)
        return best

    def terms(self, ii: Tensor, jj: Tensor, R: Tensor, blur: float = 1.0) -> Tensor:
        out = torch.zeros(len(ii), R.shape[-3])
        for p, (i, j) in enumerate(zip(ii.tolist(), jj.tolist(), strict=True)):
            if len(self.rays[i]) and len(self.rays[j]):
                res = self.residual(i, j, (R if R.ndim == 3 else R[p]).float())
                out[p] = -self.weight * res / (self.sigma * blur)
        return out


class Sum:
    """Several terms as one (what `estimate_rotations(votes=...)` takes)."""

    def __init__(self, *parts) -> None:
        self.parts = [p for p in parts if p is not None]

    def terms(self, ii: Tensor, jj: Tensor, R: Tensor, blur: float = 1.0) -> Tensor:
        return sum(p.terms(ii, jj, R, blur=blur) for p in self.parts)


ROWS = {"model": (False, False), "model + votes": (True, False),
        "model + silhouettes": (False, True), "model + votes + silhouettes": (True, True)}


def energy_term(row: str, x: Tensor, K: np.ndarray, on: np.ndarray, args):
    votes, sil = ROWS[row]
    parts = (dense_votes_for(x, K) if votes else None,
             SilhouetteTerm(on, K, args.weight, args.sigma) if sil else None)
    return Sum(*parts) if any(p is not None for p in parts) else None


def pairwise(model, seqs, args, rng) -> None:
    grid = healpix_grid(2)
    ii, jj = torch.tensor([0]), torch.tensor([1])
    errors: dict[str, list[float]] = {r: [] for r in ROWS}
    base, truth = [], []
    for _ in range(args.pairs):
        images, cams, on = seqs[int(rng.integers(len(seqs)))]
        i, j = (int(v) for v in rng.choice(len(images), 2, replace=False))
        x, K = to_tensor([images[i], images[j]]), np.stack([cams[i].K, cams[j].K])
        R_true = torch.from_numpy(cams[j].R @ cams[i].R.T).float()
        sil = SilhouetteTerm(on[[i, j]], K, args.weight, args.sigma)
        with torch.no_grad():
            feats = model.encode(x)
            e0 = model.energies(feats[:1], feats[1:], grid)[0]
            ev = dense_votes_for(x, K).terms(ii, jj, grid)[0]
            es = sil.terms(ii, jj, grid)[0]
        for row, (votes, silhouettes) in ROWS.items():
            e = e0 + (ev if votes else 0) + (es if silhouettes else 0)
            errors[row].append(math.degrees(float(rotation_angle(grid[int(e.argmax())]
                                                                 @ R_true.T))))
        base.append(math.degrees(float(rotation_angle(R_true))))
        truth.append(float(sil.residual(0, 1, R_true[None])[0]))
    print_band_table(errors, base)
    b = np.asarray(base)
    t = np.asarray(truth)
    print(f"\nThe true rotation's residual |d_min| + |d_max| (rad): median "
          f"{np.median(t):.4f}, 90th percentile {np.percentile(t, 90):.4f}; beyond 150°: median "
          f"{np.median(t[b >= 150]):.4f}\n")


def joint(model, seqs, args, rng) -> None:
    picks = rng.choice(len(seqs), min(args.sequences, len(seqs)), replace=False)
    print(f"Joint solves (coordinate ascent, fast table) of {len(picks)} sequences of "
          f"{len(seqs[0][0])} views:\n")
    print("| energy | Acc@15 | Acc@30 | s per solve |")
    print("|---|---|---|---|")
    for row in ROWS:
        errs, secs = [], 0.0
        for s in picks:
            images, cams, on = seqs[int(s)]
            x, K = to_tensor(list(images)), np.stack([c.K for c in cams])
            start = time.perf_counter()
            with torch.no_grad():
                res = estimate_rotations(model, x, seed=int(s), votes=energy_term(row, x, K, on,
                                                                                  args))
            secs += time.perf_counter() - start
            errs.extend(relative_rotation_errors(res.rotations.numpy(),
                                                 np.stack([c.R for c in cams])).tolist())
        e = np.asarray(errs)
        print(f"| {row} | {np.mean(e < 15):.3f} | {np.mean(e < 30):.3f} | "
              f"{secs / len(picks):.2f} |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache", type=Path, help="depth cache (rendered with --depth)")
    ap.add_argument("--pairs", type=int, default=300)
    ap.add_argument("--sequences", type=int, default=32)
    ap.add_argument("--weight", type=float, default=0.5)
    ap.add_argument("--sigma", type=float, default=0.02, help="radians")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model, seqs = load_model(None), load_sequences(args.cache)
    print(f"{args.cache}: {len(seqs)} sequences; weight {args.weight}, sigma {args.sigma} rad; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs\n")
    rng = np.random.default_rng(args.seed)
    if args.pairs:
        pairwise(model, seqs, args, rng)
    if args.sequences:
        joint(model, seqs, args, rng)


if __name__ == "__main__":
    main()
