"""Bench: two-view geometric factors alone and combined with the learned energy.

On rendered turntable sequences of held-out *validation* objects (never the test split; this is
where λ and the thresholds are set), dense (N views all around) and sparse (a random subset of
the same views), it prints

- factor statistics: share of pairs with a factor, their rotation errors, outlier rate;
- Acc@15 / Acc@30 of geometry-only (MST + coordinate ascent on the factors, then refinement);
- with a model (`--model PATH`, or the bundled checkpoint when it exists): learned-only vs
  hybrid for each λ in `--weights`;
- the geometry's share of wall time at N = `--views` (features + matching + RANSAC vs the whole
  learned solve).

    nice -n 15 python bench/hybrid.py --objects 8 --views 20 --sparse 5

With `--split test --ns 3,5,10,20 --colmap` it is the acceptance benchmark instead: held-out
test objects, evenly spaced subsets of each turntable in place of dense / sparse (N = 20 is
every view, N = 3 is 120° apart), and COLMAP (pycolmap: SIFT, exhaustive matching, incremental
mapping; unregistered images count as the identity) on the same full frames beside learned-only
and hybrid.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch

from relpose_cli.eval.metrics import accuracy, relative_rotation_errors
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference import geometry as geo
from relpose_cli.inference.solvers import coordinate_ascent, mst


def turntable(obj, n_views: int, rng: np.random.Generator, frame: int, realism: float):
    """Full frames (V, F, F, 3) uint8, square object boxes (V, 4), K (V, 3, 3), R (V, 3, 3).

    Cameras orbit the object's +Z axis at one elevation (U(5°, 40°)) with evenly spaced azimuths
    (random start) and mild roll, like a photo walk around an object on a table.
    """
    from relpose_cli.synthetic.objects import load_object
    from relpose_cli.synthetic.procedural import random_color
    from relpose_cli.synthetic.render import Lights
    from relpose_cli.synthetic.sequences import (
        Degrade,
        _roll,
        background,
        frame_camera,
        jitter_box,
        look_at_np,
        mask_box,
        render_frame,
    )

    ro = load_object(obj)
    lights = Lights.random(rng)
    style = ["plain", "gradient", "noise"][int(rng.integers(3))]
    base = random_color(rng, (0.0, 0.5)) * 255
    degrade = Degrade(rng, realism)
    distance = rng.uniform(2.0, 4.0)
    elevation = math.radians(rng.uniform(5, 40))
    start = rng.uniform(0, 2 * math.pi)
    up = np.array([0.0, 0.0, 1.0])
    frames, boxes, Ks, Rs = [], [], [], []
    for v in range(n_views):
        az = start + 2 * math.pi * v / n_views
        d = np.array([math.cos(elevation) * math.cos(az), math.cos(elevation) * math.sin(az),
                      math.sin(elevation)])  # fmt: skip
        R = _roll(look_at_np(d, up), math.radians(rng.uniform(-5, 5)))
        cam = frame_camera(R, distance * rng.uniform(0.95, 1.05), frame, rng.uniform(0.55, 0.8))
        img, alpha = render_frame(ro, cam, lights, background(rng, frame, style, base))
        box = mask_box(alpha)
        if box is None:
            box = np.array([0, 0, frame, frame], np.float64)
        frames.append(degrade(img))
        boxes.append(jitter_box(box, rng))
        Ks.append(cam.K)
        Rs.append(R)
    return np.stack(frames), np.stack(boxes), np.stack(Ks), np.stack(Rs)


def crops_for_model(frames, boxes, size: int) -> torch.Tensor:
    from relpose_cli.data.images import to_tensor
    from relpose_cli.synthetic.sequences import crop_resize

    return to_tensor([crop_resize(f, b, size) for f, b in zip(frames, boxes, strict=True)])


def subset_factors(factors, idx: list[int]):
    """Factors among cameras `idx`, re-indexed 0..len(idx)-1 (pairs are independent)."""
    pos = {c: k for k, c in enumerate(idx)}
    out = {}
    for (i, j), f in factors.items():
        if i in pos and j in pos:
            a, b = pos[i], pos[j]
            out[(a, b) if a < b else (b, a)] = f if a < b else f.reversed()
    return out


def solve_scorer(scorer, factors, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    init = mst(scorer).rotations
    R = coordinate_ascent(scorer, init, gen).rotations
    return geo.refine_rotations(R, factors)


def acc(R_pred, R_gt) -> tuple[float, float]:
    e = relative_rotation_errors(R_pred, R_gt)
    return accuracy(e, 15.0), accuracy(e, 30.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, default=8)
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--sparse", type=int, default=5)
    ap.add_argument("--frame", type=int, default=512, help="full render size (pixels)")
    ap.add_argument("--realism", type=float, default=1.0)
    ap.add_argument("--level", type=int, default=2, help="HEALPix level of the geometry-only grid")
    ap.add_argument("--model", default="auto", help="checkpoint path, 'auto' (bundled) or 'none'")
    ap.add_argument("--weights", default="0.3,1,3", help="λ values for hybrid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", default="val", choices=["val", "test"],
                    help="objects: val (where λ is tuned) or the held-out test split")
    ap.add_argument("--ns", default="", help="evenly spaced subsets of these sizes (3,5,10,20)")
    ap.add_argument("--colmap", action="store_true", help="add COLMAP on the full frames")
    ap.add_argument(
        "--source",
        default="all",
        choices=["all", "mesh", "procedural"],
        help="which validation objects (procedural ones are mostly textureless)",
    )
    args = ap.parse_args()
    torch.set_num_threads(1)

    from relpose_cli.synthetic.objects import list_objects

    model = None
    if args.model != "none":
        from relpose_cli.errors import RelposeError
        from relpose_cli.model.weights import load_model

        try:
            model = load_model(None if args.model == "auto" else args.model).eval()
        except RelposeError as err:
            print(f"(no model: {err}) -> geometry only")
    from relpose_cli.inference.pipeline import build_scorer

    weights = [float(w) for w in args.weights.split(",")]
    val = list_objects()[args.split]
    if args.source != "all":
        val = [o for o in val if (o.source == "procedural") == (args.source == "procedural")]
    rng = np.random.default_rng(args.seed)
    picks = rng.choice(len(val), size=min(args.objects, len(val)), replace=False)
    grid = healpix_grid(args.level, dtype=torch.float64)
    rows: dict[str, dict[str, list]] = {}
    stats = {"pairs": 0, "factors": 0, "errors": []}
    t_geo, t_learned = [], []

    def add(method: str, subset: str, value: tuple[float, float]) -> None:
        rows.setdefault(method, {}).setdefault(subset, []).append(value)

    for k in picks:
        obj = val[int(k)]
        frames, boxes, Ks, R_gt = turntable(obj, args.views, rng, args.frame, args.realism)
        t0 = time.perf_counter()
        factors = geo.estimate_factors(list(frames), boxes, Ks)
        t_geo.append(time.perf_counter() - t0)
        n = args.views
        stats["pairs"] += n * (n - 1) // 2
        stats["factors"] += len(factors)
        for (i, j), f in factors.items():
            stats["errors"].append(geo._angle_deg(f.R, R_gt[j] @ R_gt[i].T))
        sparse = sorted(rng.choice(n, size=args.sparse, replace=False).tolist())
        subsets = {"dense": list(range(n)), "sparse": sparse}
        if args.ns:  # evenly spaced subsets instead of dense / sparse
            subsets = {
                f"N={size}": np.linspace(0, n, size, endpoint=False).astype(int).tolist()
                for size in [int(x) for x in args.ns.split(",")]
            }
        crops = crops_for_model(frames, boxes, model.image_size) if model is not None else None
        for name, idx in subsets.items():
            fac = subset_factors(factors, idx)
            gt = R_gt[idx]
            only = geo.geometry_only_scorer(len(idx), grid, fac)
            add("geometry-only", name, acc(solve_scorer(only, fac), gt))
            if args.colmap:
                from relpose_cli.eval.colmap_baseline import colmap_rotations

                R_colmap = colmap_rotations(frames[idx], None, args.seed)[0]
                add("colmap", name, acc(R_colmap, gt))
            if model is None:
                continue
            t0 = time.perf_counter()
            with torch.no_grad():
                base = build_scorer(model, crops[idx])
                R_learned = solve_scorer(base, {})
            if len(idx) == n:
                t_learned.append(time.perf_counter() - t0)
            add("learned-only", name, acc(R_learned, gt))
            for w in weights:
                with torch.no_grad():
                    R_h = solve_scorer(geo.HybridScorer(base, fac, w), fac)
                add(f"hybrid λ={w:g}", name, acc(R_h, gt))
        print(f"{obj.name}: {len(factors)} factors / {n * (n - 1) // 2} pairs, "
              f"geometry {t_geo[-1]:.1f}s", flush=True)  # fmt: skip

    errs = np.array(stats["errors"])
    print(f"\nfactors: {stats['factors']}/{stats['pairs']} pairs "
          f"({stats['factors'] / max(stats['pairs'], 1):.0%})")  # fmt: skip
    if len(errs):
        print(f"factor error: median {np.median(errs):.2f}°, 90% {np.percentile(errs, 90):.2f}°, "
              f"> 15°: {(errs > 15).mean():.1%}, > 30°: {(errs > 30).mean():.1%}")  # fmt: skip
    print(f"\n{'method':<18}{'subset':<8}{'Acc@15':>8}{'Acc@30':>8}")
    for method, by_subset in rows.items():
        for subset, vals in by_subset.items():
            a = np.array(vals)
            print(f"{method:<18}{subset:<8}{a[:, 0].mean():>8.3f}{a[:, 1].mean():>8.3f}")
    g = float(np.mean(t_geo))
    line = f"\ngeometry wall time at N={args.views}: {g:.2f}s per sequence"
    if t_learned:
        lt = float(np.mean(t_learned))
        line += f"; learned solve {lt:.2f}s; geometry share {g / (g + lt):.0%}"
    print(line)


if __name__ == "__main__":
    main()
