"""Bench: local descriptors trained on dense render labels; matching accuracy by baseline band.

Renders (or reuses) two caches with depth (`python -m relpose_cli.synthetic.sequences --depth`):
training objects and held-out test objects. Every crop's stride-8 hypercolumn of the ImageNet
EfficientNet-Lite0 (`model/descriptors.py`) is computed once; a `DescriptorHead` is trained on
random view pairs of the training cache with `info_nce` on their ground-truth correspondences
(visible cells only; every cell of the other view is a negative), for `--minutes`. It prints, on
every ordered view pair of the test cache, the share of visible cells whose best match is within
one cell of the truth, by baseline band, for the raw hypercolumn (cosine) and for the head.

    python bench/descriptor_matching.py --train cache/dense_train --test cache/dense_test \
        --train-sequences 600 --test-sequences 64 --minutes 15
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from relpose_cli.data.images import to_tensor
from relpose_cli.model.backbone import EfficientNetLite0
from relpose_cli.model.descriptors import (
    DescriptorHead,
    cell_targets,
    hypercolumn,
    info_nce,
    match_accuracy,
)
from relpose_cli.model.weights import load_model
from relpose_cli.synthetic.correspondences import correspondences
from relpose_cli.synthetic.sequences import build_cache, shard_paths, shard_views

BANDS = ((0, 45), (45, 90), (90, 180))


def load(cache: Path, split: str, n: int, seed: int, views: int, size: int) -> dict:
    """Render the cache if needed; hypercolumns (Q, 472, h, w) f16, depth, cameras, R."""
    build_cache(cache, split=split, n_sequences=n, views_per_seq=views, image_size=size,
                seed=seed, mesh_fraction=0.0, depth=True, shard_size=32)
    feats_path = cache / "hypercolumns.pt"
    seqs = []
    for p in shard_paths(cache):
        with np.load(p) as z:
            images, names = z["images"], z["names"]
        for i in range(len(images)):
            depth, cams = shard_views(p, i)
            seqs.append({"images": images[i], "depth": depth, "cams": cams,
                         "name": str(names[i])})
    if feats_path.is_file():
        feats = torch.load(feats_path)
    else:
        net = EfficientNetLite0(pretrained=True).eval()
        out = []
        with torch.no_grad():
            for s in seqs:
                out.append(hypercolumn(net, to_tensor(list(s["images"]))).half())
        feats = torch.stack(out)
        torch.save(feats, feats_path)
    return {"seqs": seqs, "feats": feats}


def load_pair_bench(cache: Path, head_path: Path):
    """What the pair benches share: every (images, crop cameras) sequence of a depth cache, the
    bundled model, the ImageNet backbone and the trained descriptor head (eval mode)."""
    seqs = []
    for p in shard_paths(cache):
        with np.load(p) as z:
            images = z["images"]
        for i in range(len(images)):
            seqs.append((images[i], shard_views(p, i)[1]))
    head = DescriptorHead()
    head.load_state_dict(torch.load(head_path))
    return (seqs, load_model(None), EfficientNetLite0(pretrained=True).eval(), head.eval())


def pair_bench_parser(description: str, pairs: int) -> argparse.ArgumentParser:
    """The options the pair benches share (test cache, head, pairs, grid level, seed, threads)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--test", type=Path, default=Path("cache/dense_test"))
    ap.add_argument("--head", type=Path, default=Path("cache/dense_train/descriptor_head.pt"))
    ap.add_argument("--pairs", type=int, default=pairs)
    ap.add_argument("--level", type=int, default=1, help="HEALPix level of the scored grid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    return ap


def random_pairs(seqs: list, n: int, rng: np.random.Generator):
    """n random ordered view pairs: (images (2, 3, S, S) normalised, camera i, camera j)."""
    for _ in range(n):
        images, cams = seqs[int(rng.integers(len(seqs)))]
        i, j = (int(v) for v in rng.choice(len(images), 2, replace=False))
        yield to_tensor([images[i], images[j]]), cams[i], cams[j]


def pair_labels(seq: dict, i: int, j: int, cells: int):
    """(src, dst) visible cell matches of views i -> j, and the pair's baseline in degrees."""
    c = correspondences(seq["depth"][i], seq["cams"][i], seq["depth"][j], seq["cams"][j],
                        stride=8)
    src, dst = cell_targets(torch.from_numpy(c.pixels_i), torch.from_numpy(c.pixels_j),
                            torch.from_numpy(c.visible), cells)
    R = seq["cams"][j].R @ seq["cams"][i].R.T
    angle = math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    return src, dst, angle


def evaluate(data: dict, head: DescriptorHead | None) -> list[tuple[int, int]]:
    """Per band (hits, total) over every ordered view pair of every test sequence."""
    counts = [[0, 0] for _ in BANDS]
    cells = data["feats"].shape[-1]
    with torch.no_grad():
        for s, seq in enumerate(data["seqs"]):
            x = data["feats"][s].float()
            desc = F.normalize(x, dim=1) if head is None else head(x)
            v = len(desc)
            for i in range(v):
                for j in range(v):
                    if i == j:
                        continue
                    src, dst, angle = pair_labels(seq, i, j, cells)
                    if len(src) == 0:
                        continue
                    ok = match_accuracy(desc[i], desc[j], src, dst, cells)
                    b = next(k for k, (lo, hi) in enumerate(BANDS) if angle < hi or hi == 180)
                    counts[b][0] += int(ok.sum())
                    counts[b][1] += len(ok)
    return [tuple(c) for c in counts]


def train(data: dict, minutes: float, pairs: int, seed: int) -> tuple[DescriptorHead, list]:
    """Train a head for `minutes` on random view pairs; returns it and the loss log."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    head = DescriptorHead()
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3, weight_decay=1e-4)
    cells = data["feats"].shape[-1]
    end, log, step = time.time() + 60 * minutes, [], 0
    while time.time() < end:
        idx = rng.integers(len(data["seqs"]), size=pairs)
        losses = []
        for s in idx:
            seq = data["seqs"][s]
            i, j = rng.choice(len(seq["depth"]), 2, replace=False)
            src, dst, _ = pair_labels(seq, i, j, cells)
            if len(src) < 4:
                continue
            x = data["feats"][s][[i, j]].float()
            d = head(x)
            losses.append(info_nce(d[0], d[1], src, dst, head.log_scale.exp()))
        if not losses:
            continue
        loss = torch.stack(losses).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 25 == 0:
            log.append((step, float(loss)))
            print(f"step {step} loss {float(loss):.3f}", flush=True)
    return head, log


def _row(name: str, counts) -> str:
    cells = [f"{h / t:.3f} ({t})" if t else "–" for h, t in counts]
    hits, total = sum(h for h, _ in counts), sum(t for _, t in counts)
    return f"| {name} | " + " | ".join(cells) + f" | {hits / max(total, 1):.3f} |"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", type=Path, default=Path("cache/dense_train"))
    ap.add_argument("--test", type=Path, default=Path("cache/dense_test"))
    ap.add_argument("--train-sequences", type=int, default=600)
    ap.add_argument("--test-sequences", type=int, default=64)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--size", type=int, default=160)
    ap.add_argument("--minutes", type=float, default=15.0)
    ap.add_argument("--pairs", type=int, default=16, help="view pairs per step")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    t0 = time.time()
    tr = load(args.train, "train", args.train_sequences, args.seed, args.views, args.size)
    te = load(args.test, "test", args.test_sequences, args.seed + 1, args.views, args.size)
    print(f"data ready in {time.time() - t0:.0f} s", flush=True)
    head, log = train(tr, args.minutes, args.pairs, args.seed)
    torch.save(head.state_dict(), args.train / "descriptor_head.pt")
    print(f"\n{len(log) * 25} steps of {args.pairs} pairs in {args.minutes} min; load average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores\n")
    print("Top-1 match within one cell (20 x 20 cells of a 160-px crop), visible cells of every "
          "ordered view pair of held-out test objects (count in brackets):\n")
    print("| descriptor | 0–45° | 45–90° | 90–180° | all |")
    print("|---|---|---|---|---|")
    print(_row("ImageNet hypercolumn (cosine)", evaluate(te, None)))
    print(_row("trained head (InfoNCE)", evaluate(te, head)))
    print(_row("trained head, training objects", evaluate(
        {"seqs": tr["seqs"][:len(te["seqs"])], "feats": tr["feats"][:len(te["seqs"])]}, head)))


if __name__ == "__main__":
    main()
