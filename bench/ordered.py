"""Does the order prior lift learned-only joint accuracy on ordered captures? (issue 37)

Renders held-out objects (split val or test, `list_objects`) on ordered camera paths
(relpose_cli.synthetic.trajectories: arc, circle, sweep, turntable; 20 frames in path order,
160 px) into a cache outside git, then solves N-frame draws (evenly spaced, and one sorted random
draw per sequence) learned-only (`estimate_rotations(model, images)`, coordinate ascent, no
geometry) with and without the prior, and prints Acc@15 / Acc@30 by path, N and sampling: mean ±
standard error over sequences, and the paired difference of Acc@30 (prior - none) ± s.e.

Priors are named like ``w5`` (near term, weight 5 for list neighbours), ``w5,2`` (and 2 for
second neighbours), ``w5-t2`` (plus the pairwise turn term, weight 2, solved for both
directions), ``w5-c2`` (plus the triple form of the turn term, `TurnConsistency`, weight 2),
``-s20`` (the turn terms' softness, degrees); ``none`` is the plain solve.

  nice python bench/ordered.py render --split val --sequences 32
  nice python bench/ordered.py solve --split val --priors none w2 w5-t2 --ns 5 10 [--shard 0/2]
  python bench/ordered.py table --split val
  nice python bench/ordered.py photos ../shared/photos/posed/gold_cape --priors none w3-t3
  python bench/ordered.py table --split photos_gold_cape

Solves append to CACHE/<split>/results.jsonl (one line per sequence, path, N, sampling, prior),
so runs resume and shards can run side by side; `table` reads it.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

CACHE = Path("/work/cache_ordered")
FRAMES = 20
IMAGE_SIZE = 160


def prior_of(name: str):
    """(OrderPrior, TurnConsistency or None) of a name (module docstring); None for ``none``."""
    from relpose_cli.inference.order_prior import OrderPrior, TurnConsistency

    if name == "none":
        return None
    m = re.fullmatch(r"w([\d.,]+)(?:-t([\d.]+))?(?:-c([\d.]+))?(?:-s([\d.]+))?", name)
    if not m:
        raise SystemExit(f"bad prior name {name!r} (e.g. w5, w5,2, w5-t2, w5-c2, w5-t2-s20)")
    weights = tuple(float(w) for w in m.group(1).split(","))
    turn = float(m.group(2) or 0.0)
    scale = float(m.group(4) or 10.0)
    triple = TurnConsistency(float(m.group(3)), scale) if m.group(3) else None
    return OrderPrior(weights, turn, 1, scale), triple


def objects(split: str, count: int) -> list:
    """`count` objects of `split`, one category at a time, in a seeded shuffle."""
    from relpose_cli.synthetic.objects import list_objects

    specs = list_objects()[split]
    rng = np.random.default_rng(37)
    by_cat = defaultdict(list)
    for i in rng.permutation(len(specs)):
        by_cat[specs[i].category].append(specs[i])
    out, depth = [], 0
    cats = sorted(by_cat)
    while len(out) < count:
        for c in cats:
            if depth < len(by_cat[c]) and len(out) < count:
                out.append(by_cat[c][depth])
        depth += 1
    return out


def render(split: str, count: int) -> None:
    """Render every path kind for `count` objects of `split` into CACHE/<split>/<kind>.npz."""
    from relpose_cli.io import atomic_path
    from relpose_cli.synthetic.sequences import hash_str
    from relpose_cli.synthetic.trajectories import TRAJECTORIES, render_path

    out = CACHE / split
    out.mkdir(parents=True, exist_ok=True)
    objs = objects(split, count)
    for kind in TRAJECTORIES:
        path = out / f"{kind}.npz"
        if path.exists():
            continue
        t0 = time.time()
        ims, Rs = [], []
        for o in objs:
            rng = np.random.default_rng([37, hash_str(f"{split}/{kind}/{o.name}")])
            im, R = render_path(o, kind, FRAMES, rng, IMAGE_SIZE)
            ims.append(im)
            Rs.append(R)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, images=np.stack(ims), R=np.stack(Rs),
                                    names=np.array([o.name for o in objs]))
        print(f"{split}/{kind}: {len(objs)} sequences in {time.time() - t0:.0f} s", flush=True)


def draws(n: int, seq: int, kind: str) -> dict[str, np.ndarray]:
    """The frame indices of each sampling for sequence `seq` of path `kind` (seeded)."""
    from relpose_cli.synthetic.sequences import hash_str
    from relpose_cli.synthetic.trajectories import sample_indices

    rng = np.random.default_rng([37, n, seq, hash_str(kind)])
    return {s: sample_indices(FRAMES, n, s, rng) for s in ("uniform", "random")}


def solve(split: str, priors: list[str], ns: list[int], kinds: list[str], shard: str,
          samplings: list[str], limit: int | None = None) -> None:
    """Solve every (sequence, path, N, sampling, prior) not yet in results.jsonl."""
    import torch

    from relpose_cli.data.images import to_tensor
    from relpose_cli.eval.metrics import accuracy, relative_rotation_errors
    from relpose_cli.inference.order_prior import estimate_rotations_ordered
    from relpose_cli.inference.pipeline import estimate_rotations
    from relpose_cli.model.weights import load_model

    torch.set_num_threads(1)
    k, m = (int(v) for v in shard.split("/"))
    model = load_model(None)
    res_path = CACHE / split / "results.jsonl"
    done = set()
    if res_path.exists():
        for line in res_path.read_text().splitlines():
            r = json.loads(line)
            done.add((r["kind"], r["seq"], r["n"], r["sampling"], r["prior"]))
    with open(res_path, "a") as log:
        for kind in kinds:
            data = np.load(CACHE / split / f"{kind}.npz")
            images, Rgt = data["images"], data["R"]
            for seq in range(k, min(len(images), limit or len(images)), m):
                for n in ns:
                    for sampling, idx in draws(n, seq, kind).items():
                        if sampling not in samplings:
                            continue
                        x = to_tensor(list(images[seq][idx]))
                        for name in priors:
                            if (kind, seq, n, sampling, name) in done:
                                continue
                            t0 = time.time()
                            prior = prior_of(name)
                            if prior is None:
                                R = estimate_rotations(model, x).rotations
                                turn = 0
                            else:
                                res, used = estimate_rotations_ordered(model, x, *prior)
                                R, turn = res.rotations, used.turn
                            err = relative_rotation_errors(R, Rgt[seq][idx])
                            row = {"kind": kind, "seq": seq, "n": n, "sampling": sampling,
                                   "prior": name, "acc15": accuracy(err, 15),
                                   "acc30": accuracy(err, 30), "turn": turn,
                                   "seconds": round(time.time() - t0, 2)}
                            log.write(json.dumps(row) + "\n")
                            log.flush()
                print(f"{split}/{kind} seq {seq} done", flush=True)


def photos(folder: Path, priors: list[str], ns: list[int], random_draws: int) -> None:
    """The same solves on a posed photo set whose file names follow the capture (boxes from its
    masks, ground truth from cameras_gt.json): N evenly spaced photos and `random_draws` sorted
    random draws per N. Appends to CACHE/photos_<name>/results.jsonl (kind = the set's name)."""
    import torch

    from relpose_cli.data.folder import load_crops, load_photo_set
    from relpose_cli.data.images import to_tensor
    from relpose_cli.eval.metrics import accuracy, relative_rotation_errors
    from relpose_cli.inference.order_prior import estimate_rotations_ordered
    from relpose_cli.inference.pipeline import estimate_rotations
    from relpose_cli.model.weights import load_model
    from relpose_cli.synthetic.trajectories import sample_indices

    torch.set_num_threads(1)
    ps = load_photo_set(folder)
    if ps.gt is None or ps.box_sources[0] != "masks":
        raise SystemExit(f"{folder}: needs cameras_gt.json and masks/")
    crops = np.stack([c.image for c in load_crops(ps, IMAGE_SIZE)])
    Rgt = np.stack([ps.gt[n].R for n in ps.names])
    model = load_model(None)
    out = CACHE / f"photos_{folder.name}"
    out.mkdir(parents=True, exist_ok=True)
    res_path = out / "results.jsonl"
    done = set()
    if res_path.exists():
        for line in res_path.read_text().splitlines():
            r = json.loads(line)
            done.add((r["seq"], r["n"], r["sampling"], r["prior"]))
    with open(res_path, "a") as log:
        for n in ns:
            rng = np.random.default_rng([37, n])
            sets = [("uniform", sample_indices(len(crops), n, "uniform", rng))]
            sets += [("random", sample_indices(len(crops), n, "random", rng))
                     for _ in range(random_draws)]
            for seq, (sampling, idx) in enumerate(sets):
                x = to_tensor(list(crops[idx]))
                for name in priors:
                    if (seq, n, sampling, name) in done:
                        continue
                    prior = prior_of(name)
                    if prior is None:
                        R, turn = estimate_rotations(model, x).rotations, 0
                    else:
                        res, used = estimate_rotations_ordered(model, x, *prior)
                        R, turn = res.rotations, used.turn
                    err = relative_rotation_errors(R, Rgt[idx])
                    log.write(json.dumps({"kind": folder.name, "seq": seq, "n": n,
                                          "sampling": sampling, "prior": name,
                                          "acc15": accuracy(err, 15), "acc30": accuracy(err, 30),
                                          "turn": turn}) + "\n")
                    log.flush()
            print(f"{folder.name} N={n} done", flush=True)


def _ms(v: list[float]) -> str:
    a = np.asarray(v, dtype=np.float64)
    se = a.std(ddof=1) / math.sqrt(len(a)) if len(a) > 1 else float("nan")
    return f"{a.mean():.3f} ± {se:.3f}"


def table(split: str, baseline: str = "none") -> None:
    """Print Acc@15/30 per (path, N, sampling, prior) and the paired Acc@30 gain over none.
    split: val, test, or photos_<name>."""
    rows = [json.loads(x) for x in (CACHE / split / "results.jsonl").read_text().splitlines()]
    by = {(r["kind"], r["n"], r["sampling"], r["prior"], r["seq"]): r for r in rows}
    keys = sorted({(r["kind"], r["n"], r["sampling"]) for r in rows})
    priors = sorted({r["prior"] for r in rows}, key=lambda p: (p != baseline, p))
    print(f"split {split}: learned-only coordinate ascent, mean ± s.e. over sequences")
    print("| path | N | sampling | prior | seqs | Acc@15 | Acc@30 | ΔAcc@30 (paired) |")
    print("|---|---|---|---|---|---|---|---|")
    pooled: dict = defaultdict(lambda: defaultdict(list))
    for kind, n, sampling in keys:
        for p in priors:
            seqs = sorted(s for (kk, nn, ss, pp, s) in by if (kk, nn, ss, pp) == (kind, n,
                                                                                  sampling, p))
            if not seqs:
                continue
            a15 = [by[(kind, n, sampling, p, s)]["acc15"] for s in seqs]
            a30 = [by[(kind, n, sampling, p, s)]["acc30"] for s in seqs]
            both = [s for s in seqs if (kind, n, sampling, baseline, s) in by]
            diff = [by[(kind, n, sampling, p, s)]["acc30"]
                    - by[(kind, n, sampling, baseline, s)]["acc30"] for s in both]
            d = "" if p == baseline else _ms(diff)
            print(f"| {kind} | {n} | {sampling} | {p} | {len(seqs)} | {_ms(a15)} | {_ms(a30)} "
                  f"| {d} |")
            if p != baseline:
                group = "sweep" if kind == "sweep" else "ordered (arc, circle, turntable)"
                for s, dv in zip(both, diff, strict=True):
                    pooled[(group, n, p)][s].append(dv)
    print("\npooled paired ΔAcc@30: each object's mean over its paths and samplings, then mean ±"
          " s.e. over objects (sequence i of every path is the same object)")
    print("| paths | N | prior | objects | cells | ΔAcc@30 |")
    print("|---|---|---|---|---|---|")
    for (group, n, p), per in sorted(pooled.items()):
        cells = sum(len(v) for v in per.values())
        print(f"| {group} | {n} | {p} | {len(per)} | {cells} "
              f"| {_ms([float(np.mean(v)) for v in per.values()])} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render")
    r.add_argument("--split", default="val", choices=("val", "test"))
    r.add_argument("--sequences", type=int, default=32)
    s = sub.add_parser("solve")
    s.add_argument("--split", default="val", choices=("val", "test"))
    s.add_argument("--priors", nargs="+", default=["none", "w5"])
    s.add_argument("--ns", nargs="+", type=int, default=[5, 10])
    s.add_argument("--kinds", nargs="+", default=["arc", "circle", "sweep", "turntable"])
    s.add_argument("--samplings", nargs="+", default=["uniform", "random"])
    s.add_argument("--shard", default="0/1")
    s.add_argument("--limit", type=int, default=None, help="only the first LIMIT sequences")
    ph = sub.add_parser("photos")
    ph.add_argument("folder", type=Path)
    ph.add_argument("--priors", nargs="+", default=["none", "w5"])
    ph.add_argument("--ns", nargs="+", type=int, default=[5, 10])
    ph.add_argument("--random-draws", type=int, default=4)
    t = sub.add_parser("table")
    t.add_argument("--split", default="val", help="val, test or photos_<name>")
    a = ap.parse_args(argv)
    if a.cmd == "render":
        render(a.split, a.sequences)
    elif a.cmd == "solve":
        solve(a.split, a.priors, a.ns, a.kinds, a.shard, a.samplings, a.limit)
    elif a.cmd == "photos":
        photos(a.folder, a.priors, a.ns, a.random_draws)
    else:
        table(a.split)
    return 0


if __name__ == "__main__":
    sys.exit(main())
