"""End-to-end time of `relpose pairwise` (process start, model load, 2 crops, 50,000 rotations,
JSON and plot) on two sample images, plus an in-process breakdown.

    python bench/pairwise_speed.py [--weights PATH] [--samples 50000] [--runs 3]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--samples", type=int, default=50000)
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    images = sorted((ROOT / "sample_images" / "mug" / "images").glob("*.jpg"))
    a, b = str(images[0]), str(images[2])
    extra = ["--weights", args.weights] if args.weights else []
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.runs):
            cmd = [sys.executable, "-m", "relpose_cli", "pairwise", a, b, "--samples",
                   str(args.samples), "--json", f"{tmp}/p.json", "--plot", f"{tmp}/p.png", *extra]
            t = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            times.append(time.perf_counter() - t)

    import torch

    from relpose_cli.cli.pairwise_cmd import _crop
    from relpose_cli.data.images import to_tensor
    from relpose_cli.geometry.so3_grid import uniform_samples
    from relpose_cli.inference.distribution import find_modes, pair_distribution
    from relpose_cli.model.weights import load_model

    t0 = time.perf_counter()
    model = load_model(args.weights)
    t1 = time.perf_counter()
    with torch.no_grad():
        feats = model.encode(to_tensor([_crop(Path(a), model.image_size),
                                        _crop(Path(b), model.image_size)]))
    t2 = time.perf_counter()
    rots = uniform_samples(args.samples, torch.Generator().manual_seed(0))
    dist = pair_distribution(model, feats[0], feats[1], rots)
    t3 = time.perf_counter()
    find_modes(dist)
    t4 = time.perf_counter()
    print("| step | seconds |\n|---|---|")
    total = statistics.median(times)
    print(f"| end to end (`relpose pairwise`, median of {args.runs}) | {total:.2f} |")
    print(f"| load model | {t1 - t0:.2f} |")
    print(f"| read + crop + features (2 images) | {t2 - t1:.2f} |")
    print(f"| energies + softmax ({args.samples} rotations) | {t3 - t2:.2f} |")
    print(f"| modes (NMS) | {t4 - t3:.2f} |")
    print(f"probabilities sum to {float(dist.probs.sum()):.6f}")


if __name__ == "__main__":
    main()
