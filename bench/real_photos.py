"""Bench: the learned model on real photos, against COLMAP where COLMAP can register them.

The real sets in `../shared/photos/` have no ground-truth cameras. Their backgrounds are static,
so a COLMAP reconstruction of the full frames (SIFT, exhaustive matching, incremental mapping, as
in `relpose_cli/eval/colmap_baseline.py`) gives reference rotations for the frames it registers;
CO3D's own cameras come from COLMAP too. For every ordered pair of registered frames it prints
the error of

- the model's pairwise top-1 (argmax of the energy over the 36,864-rotation grid),
- the joint solve of the whole set (`relpose solve` defaults, geometry off: learned only),

plus the pair's baseline (angle of the COLMAP relative rotation). Frames COLMAP cannot register
are still part of the solve; they only have no reference. With few registered frames the numbers
are a small-sample check of the domain gap, not an accuracy estimate.

    P=../shared/photos; python bench/real_photos.py $P/co3d_subset/*/* $P/raydiffusion_examples/*
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from relpose_cli.data.folder import load_crops, load_photo_set
from relpose_cli.data.images import to_tensor
from relpose_cli.eval.colmap_baseline import run_colmap
from relpose_cli.eval.metrics import (
    accuracy,
    pair_indices,
    relative_rotation_errors,
    rotation_errors,
)
from relpose_cli.geometry.rotations import rotation_angle
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference.pairwise import encode_images
from relpose_cli.inference.pipeline import estimate_rotations
from relpose_cli.model.weights import load_model


def reference_rotations(photo_set) -> dict[int, np.ndarray]:
    """{image index: COLMAP R_cam_from_world} for the frames the largest model registered."""
    folder = photo_set.paths[0].parent
    with tempfile.TemporaryDirectory(prefix="relpose-real-") as tmp:
        reg = run_colmap(folder, Path(tmp), photo_set.names)
    return {k: reg[n] for k, n in enumerate(photo_set.names) if n in reg}


def pair_errors(model, images: torch.Tensor, ref: dict[int, np.ndarray], grid: torch.Tensor):
    """Baselines, pairwise top-1 errors and joint-solve errors (degrees) of registered pairs."""
    keys = sorted(ref)
    R_ref = torch.from_numpy(np.stack([ref[k] for k in keys]))
    i, j = pair_indices(len(keys))
    rel = R_ref[j] @ R_ref[i].transpose(-1, -2)  # reference R_j_from_i, in pair_indices order
    feats = encode_images(model, images)
    with torch.no_grad():
        top1 = torch.stack([
            grid[model.energies(feats[keys[a]][None], feats[keys[b]][None], grid)[0].argmax()]
            for a, b in zip(i, j, strict=True)
        ])
    joint = relative_rotation_errors(estimate_rotations(model, images).rotations[keys], R_ref)
    return np.degrees(rotation_angle(rel).numpy()), rotation_errors(top1, rel), joint


def _acc(e: np.ndarray) -> str:
    return f"{100 * accuracy(e, 15):.0f} / {100 * accuracy(e, 30):.0f}" if len(e) else "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sets", nargs="+", type=Path,
                    help="photo-set folders (images/ plus masks/ or bboxes.json)")
    ap.add_argument("--weights", type=Path, default=None, help="checkpoint (default: bundled)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(args.weights).eval()
    grid = healpix_grid(3)
    print("| set | frames | registered | pairs | median baseline | pairwise Acc@15 / 30 (%) "
          "| joint Acc@15 / 30 (%) |")
    print("|---|---|---|---|---|---|---|")
    allb, allp, allj = [], [], []
    for folder in args.sets:
        ps = load_photo_set(folder)
        ref = reference_rotations(ps)
        if len(ref) < 2:
            print(f"| {folder.name} | {len(ps.names)} | {len(ref)} | 0 | - | - | - |")
            continue
        images = to_tensor([c.image for c in load_crops(ps, model.image_size)])
        b, p, j = pair_errors(model, images, ref, grid)
        allb.append(b), allp.append(p), allj.append(j)
        print(f"| {folder.name} | {len(ps.names)} | {len(ref)} | {len(b)} | {np.median(b):.0f}° "
              f"| {_acc(p)} | {_acc(j)} |", flush=True)
    if allb:
        b, p, j = (np.concatenate(x) for x in (allb, allp, allj))
        print(f"| all | | | {len(b)} | {np.median(b):.0f}° | {_acc(p)} | {_acc(j)} |")


if __name__ == "__main__":
    main()
