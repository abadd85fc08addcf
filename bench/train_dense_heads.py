"""Train the dense-vote heads (relpose_cli/model/dense_votes.py) on depth caches of renders.

Both heads read the stride-8 hypercolumn of the ImageNet EfficientNet-Lite0, whose three tapped
maps are computed once per crop and kept in memory (float16):
- the descriptor head, `--minutes` of InfoNCE on the ground-truth cell correspondences of random
  view pairs (`descriptors.info_nce`; every cell of the other view is a negative), 16 pairs a step;
- the objectness head, `--objectness-minutes` of per-cell binary cross-entropy against "more than
  half of the cell's pixels are on the object" (finite depth).
`--tune` also fine-tunes, with the descriptor head, a copy of the backbone blocks that make the
middle (stride-16) map (`dense_votes.tuned_blocks`); `--init` starts from a bundle (with
`--objectness-minutes 0` its objectness head is kept). Checkpoints go to `--out` every 5
minutes and a rerun resumes from them; the result is written as the bundle `relpose` loads
(`--bundle`, default the package's weights folder).

    python bench/train_dense_heads.py cache/d17_train cache/dense_train --minutes 35 \
        --objectness-minutes 5 --out runs/dense_heads --threads 1
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from relpose_cli.data.images import to_tensor
from relpose_cli.model.backbone import EfficientNetLite0
from relpose_cli.model.dense_votes import (
    BUNDLED_HEADS,
    DenseHeads,
    load_heads,
    object_cells,
    save_heads,
    tuned_blocks,
)
from relpose_cli.model.descriptors import info_nce, stack_taps, taps
from relpose_cli.synthetic.sequences import shard_views

sys.path.insert(0, str(Path(__file__).resolve().parent))
from descriptor_matching import pair_labels  # noqa: E402  (the first stage's cell labels)

SAVE_EVERY = 300.0  # seconds between checkpoints


def load_caches(folders: list[Path], net) -> tuple[list[dict], list[list[torch.Tensor]]]:
    """Every sequence of the caches' shards (any *.npz, so linked folders work): depth and crop
    cameras, and its views' tapped maps (`descriptors.taps`, float16)."""
    seqs, feats = [], []
    with torch.no_grad():
        for folder in folders:
            for path in sorted(folder.glob("*.npz")):
                with np.load(path) as z:
                    images = z["images"]
                for i in range(len(images)):
                    depth, cams = shard_views(path, i)
                    seqs.append({"depth": depth.astype(np.float16), "cams": cams})
                    feats.append([m.half() for m in taps(net, to_tensor(list(images[i])))])
                print(f"{path}: {len(seqs)} sequences", flush=True)
    return seqs, feats


def descriptor_loss(heads: DenseHeads, seqs: list[dict], feats: list, picks: list
                    ) -> torch.Tensor | None:
    """Mean InfoNCE over view pairs (s, i, j) of the sequences (i -> j; pairs with fewer than 4
    visible cell matches are skipped); the descriptors of all their crops in one batch."""
    labels, crops = [], []
    for s, i, j in picks:
        full = {"depth": seqs[s]["depth"].astype(np.float32), "cams": seqs[s]["cams"]}
        src, dst, _ = pair_labels(full, i, j, feats[s][0].shape[-1])
        if len(src) >= 4:
            labels.append((src, dst))
            crops.extend([(s, i), (s, j)])
    if not labels:
        return None
    maps = [torch.stack([feats[s][k][v] for s, v in crops]).float() for k in range(3)]
    d = heads.descriptors(maps)
    scale = heads.descriptor.log_scale.exp()
    return torch.stack([info_nce(d[2 * n], d[2 * n + 1], src, dst, scale)
                        for n, (src, dst) in enumerate(labels)]).mean()


def object_loss(heads: DenseHeads, seq: dict, feats: list) -> torch.Tensor:
    """Per-cell binary cross-entropy of the objectness logits of a sequence's views."""
    target = object_cells(np.isfinite(seq["depth"]), feats[0].shape[-1])
    logits = heads.objectness(stack_taps([m.float() for m in feats]))[:, 0]
    return F.binary_cross_entropy_with_logits(logits, torch.from_numpy(target).float())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("caches", nargs="+", type=Path, help="depth caches (rendered with --depth)")
    ap.add_argument("--minutes", type=float, default=35.0, help="descriptor head")
    ap.add_argument("--objectness-minutes", type=float, default=5.0)
    ap.add_argument("--pairs", type=int, default=16, help="view pairs per descriptor step")
    ap.add_argument("--out", type=Path, default=Path("runs/dense_heads"))
    ap.add_argument("--bundle", type=Path, default=BUNDLED_HEADS)
    ap.add_argument("--tune", action="store_true", help="fine-tune the stride-16 blocks too")
    ap.add_argument("--init", type=Path, help="start from this bundle")
    ap.add_argument("--lr", type=float, default=1e-3, help="descriptor head (tuned blocks: 0.1x)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    net = EfficientNetLite0(pretrained=True).eval()
    seqs, feats = load_caches(args.caches, net)
    print(f"hypercolumns of {len(seqs)} sequences in {time.time() - t0:.0f} s", flush=True)

    heads = DenseHeads()
    if args.init is not None:
        heads = load_heads(args.init)
    if args.tune and heads.tuned is None:
        heads.tuned = tuned_blocks(net)
    heads.eval()  # the tuned blocks keep ImageNet's BatchNorm statistics

    def optimiser(stage: str) -> torch.optim.Optimizer:
        """Each stage trains its own head (the descriptor's with the tuned blocks)."""
        if stage == "descriptor":
            groups = [{"params": heads.descriptor.parameters(), "lr": args.lr}]
            if heads.tuned is not None:
                groups.append({"params": heads.tuned.parameters(), "lr": 0.1 * args.lr})
            return torch.optim.AdamW(groups, weight_decay=1e-4)
        return torch.optim.AdamW(heads.objectness.parameters(), lr=1e-3)

    ckpt = args.out / "checkpoint.pt"
    state = {"stage": "descriptor", "seconds": 0.0, "steps": 0}
    saved = torch.load(ckpt) if ckpt.is_file() else None
    if saved is not None:
        heads.load_state_dict(saved["heads"])
        state = saved["state"]
        print(f"resumed: {state}", flush=True)
    opt = optimiser(state["stage"])
    if saved is not None:
        opt.load_state_dict(saved["opt"])

    def save() -> None:
        torch.save({"heads": heads.state_dict(), "opt": opt.state_dict(), "state": state},
                   ckpt.with_suffix(".tmp"))
        ckpt.with_suffix(".tmp").replace(ckpt)

    stages = [("descriptor", args.minutes), ("objectness", args.objectness_minutes)]
    order = [name for name, _ in stages]
    for name, minutes in stages:
        if order.index(name) < order.index(state["stage"]):
            continue
        last_save, start = time.time(), time.time() - state["seconds"]
        while time.time() - start < 60 * minutes:
            if name == "descriptor":
                picks = []
                for s in rng.integers(len(seqs), size=args.pairs):
                    i, j = (int(v) for v in rng.choice(len(feats[s][0]), 2, replace=False))
                    picks.append((int(s), i, j))
                loss = descriptor_loss(heads, seqs, feats, picks)
                if loss is None:
                    continue
            else:
                picks = rng.integers(len(seqs), size=8)
                loss = torch.stack([object_loss(heads, seqs[s], feats[s]) for s in picks]).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            state["steps"] += 1
            state["seconds"] = time.time() - start
            if state["steps"] % 100 == 0:
                print(f"{name} step {state['steps']} loss {float(loss):.3f} "
                      f"{state['seconds']:.0f} s", flush=True)
            if time.time() - last_save > SAVE_EVERY:
                save()
                last_save = time.time()
        if name == "descriptor":
            state.update(stage="objectness", seconds=0.0, descriptor_steps=state["steps"],
                         steps=0)
            opt = optimiser("objectness")
        save()
    meta = {"caches": [str(c) for c in args.caches], "sequences": len(seqs),
            "descriptor_minutes": args.minutes, "objectness_minutes": args.objectness_minutes,
            "descriptor_steps": state.get("descriptor_steps"), "objectness_steps": state["steps"],
            "seed": args.seed, "tuned": heads.tuned is not None,
            "init": None if args.init is None else str(args.init)}
    save_heads(heads, args.bundle, meta)
    print(f"wrote {args.bundle}: {meta}", flush=True)


if __name__ == "__main__":
    main()
