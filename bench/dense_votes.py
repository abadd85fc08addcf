"""Bench: the bundled model with and without the dense-vote term, on a depth cache of renders.

The cache must be rendered with `--depth` (it stores each crop's intrinsics, which the votes use).
Two tables, the same pairs and sequences for both rows:
- pairwise top-1 over the level-2 HEALPix grid (4,608 rotations) of `--pairs` random ordered
  view pairs: Acc@15 / Acc@30 and Acc@30 per baseline band;
- joint solves (`estimate_rotations`, the default fast table and coordinate ascent, as
  `relpose solve --geometry off`) of `--sequences` random sequences with all their views:
  Acc@15 / Acc@30 over all ordered pairs, and seconds per solve (votes included);
then the objectness head's IoU with the cells on the object, over those sequences' crops.
`--variants` adds vote rows with other settings (weight, match confidence, a cap on the
matches, another heads bundle), all on the same pairs and sequences.

    python bench/dense_votes.py cache/d17_test --pairs 600 --sequences 128
    python bench/dense_votes.py cache/d17_val --variants ",0.1:0.01,::64,:::runs/tuned/heads.pt"
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from relpose_cli.data.images import to_tensor
from relpose_cli.eval.metrics import accuracy_row, relative_rotation_errors
from relpose_cli.geometry.rotations import rotation_angle
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference.pipeline import dense_models, dense_votes_for, estimate_rotations
from relpose_cli.model.dense_votes import describe, object_cells
from relpose_cli.model.weights import load_model
from relpose_cli.synthetic.sequences import shard_paths, shard_views


def load_sequences(cache: Path) -> list[tuple[np.ndarray, list, np.ndarray]]:
    """(images (V, S, S, 3), crop cameras, on-object pixels (V, S, S)) of every sequence of a
    depth cache."""
    out = []
    for path in shard_paths(cache):
        with np.load(path) as z:
            images = z["images"]
        for i in range(len(images)):
            depth, cams = shard_views(path, i)
            out.append((images[i], cams, np.isfinite(depth)))
    return out


def print_band_table(errors: dict[str, list], baselines: list) -> None:
    """The pairwise top-1 table: Acc@15 / Acc@30 and Acc@30 by baseline band, a row per energy."""
    b = torch.tensor(baselines)
    counts = [int(m.sum()) for m in (b < 45, (b >= 45) & (b < 90), b >= 90)]
    print(f"Pairwise top-1, level-2 grid, {len(b)} pairs ({counts[0]} / {counts[1]} / "
          f"{counts[2]} by band):\n")
    print("| energy | Acc@15 | Acc@30 | Acc@30 0–45° | 45–90° | 90–180° |")
    print("|---|---|---|---|---|---|")
    for name, e in errors.items():
        row = accuracy_row(torch.tensor(e), b)
        print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in row) + " |", flush=True)


def objectness_iou(seqs: list, picks: np.ndarray) -> list[float]:
    """IoU of the objectness head's cells with the cells on the object, per crop."""
    heads, backbone = dense_models()
    out = []
    for s in picks:
        images, _, on = seqs[int(s)]
        _, obj = describe(heads, backbone, to_tensor(list(images)))
        cells = int(round(obj.shape[1] ** 0.5))
        truth = torch.from_numpy(object_cells(on, cells).reshape(len(on), -1))
        out.extend(((obj & truth).sum(1) / (obj | truth).sum(1).clamp(min=1)).tolist())
    return out


def variants(spec: str) -> dict[str, dict | None]:
    """Rows: the model alone, then one per `weight:confidence:max_matches:heads` of the
    comma-separated spec (an empty field: the module's default; heads: a bundle's path)."""
    rows: dict[str, dict | None] = {"bundled model": None}
    for item in spec.split(","):
        w, c, k, h = (item.split(":") + ["", "", ""])[:4]
        opts: dict = {"weight": float(w)} if w else {}
        if h:
            opts["heads"] = Path(h)
        if c:
            opts["confidence"] = float(c)
        if k:
            opts["max_matches"] = int(k)
        rows["model + dense votes" + (f" ({item})" if item else "")] = opts
    return rows


def pairwise(model, seqs: list, n_pairs: int, rng: np.random.Generator,
             rows: dict[str, dict | None]) -> dict[str, list]:
    """Top-1 errors (degrees) of each row, and the baselines, over random ordered view pairs."""
    grid = healpix_grid(2)
    errors: dict[str, list] = {name: [] for name in rows} | {"baseline": []}
    ii, jj = torch.tensor([0]), torch.tensor([1])
    for _ in range(n_pairs):
        images, cams, _ = seqs[int(rng.integers(len(seqs)))]
        i, j = (int(v) for v in rng.choice(len(images), 2, replace=False))
        x = to_tensor([images[i], images[j]])
        K = np.stack([cams[i].K, cams[j].K])
        R_true = torch.from_numpy(cams[j].R @ cams[i].R.T).float()
        with torch.no_grad():
            feats = model.encode(x)
            energy = model.energies(feats[:1], feats[1:], grid)[0]
            for name, opts in rows.items():
                e = energy if opts is None else (
                    energy + dense_votes_for(x, K, **opts).terms(ii, jj, grid)[0])
                err = rotation_angle(grid[int(e.argmax())] @ R_true.T)
                errors[name].append(math.degrees(float(err)))
        errors["baseline"].append(math.degrees(float(rotation_angle(R_true))))
    return errors


def joint(model, seqs: list, picks: np.ndarray,
          rows: dict[str, dict | None]) -> dict[str, tuple[list, float]]:
    """Relative-rotation errors of every ordered pair and the seconds, per row."""
    out: dict[str, tuple[list, float]] = {}
    for name, opts in rows.items():
        errs, secs = [], 0.0
        for s in picks:
            images, cams, _ = seqs[int(s)]
            x = to_tensor(list(images))
            start = time.perf_counter()
            with torch.no_grad():
                votes = (None if opts is None
                         else dense_votes_for(x, np.stack([c.K for c in cams]), **opts))
                res = estimate_rotations(model, x, seed=int(s), votes=votes)
            secs += time.perf_counter() - start
            R_gt = np.stack([c.R for c in cams])
            errs.extend(relative_rotation_errors(res.rotations.numpy(), R_gt).tolist())
        out[name] = (errs, secs / len(picks))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache", type=Path, help="depth cache (rendered with --depth)")
    ap.add_argument("--pairs", type=int, default=600)
    ap.add_argument("--sequences", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--variants", default="", help="comma-separated weight:confidence:max_matches"
                    ":heads of the vote rows (empty fields: the defaults; default: one row of "
                    "defaults)")
    args = ap.parse_args()
    rows = variants(args.variants)
    torch.set_num_threads(args.threads)
    model = load_model(None)
    seqs = load_sequences(args.cache)
    rng = np.random.default_rng(args.seed)
    print(f"{args.cache}: {len(seqs)} sequences; load average {os.getloadavg()[0]:.2f} on "
          f"{os.cpu_count()} CPUs\n")
    if args.pairs:
        errors = pairwise(model, seqs, args.pairs, rng, rows)
        print_band_table(errors, errors.pop("baseline"))
    if args.sequences:
        picks = rng.choice(len(seqs), min(args.sequences, len(seqs)), replace=False)
        views = len(seqs[0][0])
        print(f"\nJoint solves (coordinate ascent, fast table) of {len(picks)} sequences of "
              f"{views} views:\n")
        print("| energy | Acc@15 | Acc@30 | s per solve |")
        print("|---|---|---|---|")
        for name, (errs, secs) in joint(model, seqs, picks, rows).items():
            e = np.asarray(errs)
            print(f"| {name} | {np.mean(e < 15):.3f} | {np.mean(e < 30):.3f} | {secs:.2f} |",
                  flush=True)
        iou = np.asarray(objectness_iou(seqs, picks))
        print(f"\nObjectness head against the cells on the object, {len(iou)} crops: median IoU "
              f"{np.median(iou):.3f}, mean {iou.mean():.3f}, {np.mean(iou < 0.5):.1%} below 0.5")


if __name__ == "__main__":
    main()
