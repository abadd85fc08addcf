"""Training-step throughput (pairs per second) of `relpose train` on this machine.

    python bench/train_throughput.py [--steps 10] [--candidates 192,1024] [--threads 2]

Uses random crops (the cost does not depend on content) and the default lite0-synthetic preset;
prints one table row per setting, plus the one-off cost of caching the frozen trunk per image.
"""

from __future__ import annotations

import argparse
import time

import torch

from relpose_cli.config import preset
from relpose_cli.geometry.rotations import random_rotations
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.model.relpose import RelPoseModel
from relpose_cli.train.data import SequenceBank, cache_trunk
from relpose_cli.train.trainer import TrainStep


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--candidates", default="192,1024")
    ap.add_argument("--batch-sequences", type=int, default=6)
    ap.add_argument("--views", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = preset("lite0-synthetic")
    model = RelPoseModel(cfg)
    B, V = args.batch_sequences, args.views
    M = B * V
    bank = SequenceBank(
        torch.randint(0, 255, (M, cfg.image_size, cfg.image_size, 3), dtype=torch.uint8),
        random_rotations(M),
        torch.arange(B).repeat_interleave(V),
    )
    t = time.perf_counter()
    cache_trunk(bank, model.backbone.trunk, cfg.image_size)
    trunk_ms = (time.perf_counter() - t) / M * 1000
    model.train()
    model.backbone.eval()
    steps = {False: TrainStep(model), True: TrainStep(model, shared_negatives=True)}
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)
    grid = healpix_grid(3)
    gen = torch.Generator().manual_seed(0)
    pairs = B * V * (V - 1)
    print(
        f"image size {cfg.image_size}, fine-tuned from block {cfg.trainable_from}, "
        f"{B} sequences x {V} views = {pairs} pairs/step, {args.threads} threads"
    )
    print(f"frozen trunk (cached once per image): {trunk_ms:.1f} ms/image")
    print(f"{'candidates':>10} | {'negatives':>10} | {'s/step':>7} | {'pairs/s':>8}")
    for k in [int(x) for x in args.candidates.split(",")]:
        for shared, step in steps.items():
            for i in range(args.steps + 1):
                if i == 1:
                    t = time.perf_counter()
                loss, _ = step(bank.trunk, bank.R, V, k, grid, gen)
                opt.zero_grad()
                loss.backward()
                opt.step()
            dt = (time.perf_counter() - t) / args.steps
            kind = "shared" if shared else "per pair"
            print(f"{k:>10} | {kind:>10} | {dt:>7.3f} | {pairs / dt:>8.1f}")


if __name__ == "__main__":
    main()
