"""Wall time, accuracy and peak memory of the joint solvers for N = 3, 5, 10, 20 images.

Two kinds of model:
  --model synthetic  a cheap stand-in with a known answer: every pair has the true relative
                     rotation as one mode and a 180°-flipped decoy whose height varies by pair
                     (sometimes above the truth), plus a smooth perturbation. Accuracy is
                     meaningful, timing of the network is not.
  --model full       the real architecture (EfficientNet-Lite0 + 256-wide head), randomly
                     initialised: timing is meaningful, accuracy is not.
  --model PATH       a checkpoint (relpose_cli.model.weights.load_model) on `trials` rendered
                     held-out test objects (turntable band, one object per trial).
Faithful coordinate ascent runs `--faithful-iterations` steps and its time is extrapolated to
the paper's 200 steps.

    nice -n 15 python bench/solve_speed.py --model synthetic
    nice -n 15 python bench/solve_speed.py --model full --sizes 5,20 --trials 1
"""

from __future__ import annotations

import argparse
import math
import resource
import time

import numpy as np
import torch

from relpose_cli.eval.metrics import accuracy, relative_rotation_errors
from relpose_cli.geometry.rotations import axis_angle_to_matrix, random_rotations
from relpose_cli.inference.options import SolveOptions
from relpose_cli.inference.pipeline import build_scorer
from relpose_cli.inference.solvers import coordinate_ascent, mst, sequential


class SyntheticModel:
    """Fake model: an 'image' carries its true rotation and a random code in its first pixels."""

    image_size = 8

    def __init__(self, kappa: float = 15.0, decoy: float = 1.2, wiggle: float = 0.5) -> None:
        self.kappa, self.decoy, self.wiggle = kappa, decoy, wiggle
        self.flip = axis_angle_to_matrix(torch.tensor([0.0, math.pi, 0.0], dtype=torch.float64))
        self.W = torch.randn(9, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        return images[:, 0, 0, :13].double()

    def energies(self, fi, fj, R):
        G = fj[:, :9].reshape(-1, 3, 3) @ fi[:, :9].reshape(-1, 3, 3).transpose(-1, -2)
        Rd = R.double() if R.ndim == 4 else R.double()[None].expand(len(fi), -1, -1, -1)
        true = self.kappa * ((G[:, None] * Rd).sum((-1, -2)) - 3.0)
        D = self.flip @ G
        offset = self.decoy * (fi[:, 9:] * fj[:, 9:]).sum(-1, keepdim=True)  # varies by pair
        wrong = self.kappa * ((D[:, None] * Rd).sum((-1, -2)) - 3.0) + offset
        smooth = self.wiggle * torch.sin(Rd.reshape(*Rd.shape[:2], 9) @ self.W).sum(-1)
        return (torch.logaddexp(true, wrong) + smooth).float()


def synthetic_set(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    R = random_rotations(n, gen, torch.float64)
    img = torch.zeros(n, 3, 8, 16, dtype=torch.float64)
    img[:, 0, 0, :9] = R.reshape(n, 9)
    img[:, 0, 0, 9:13] = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    return img, R


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(model, images, R_gt, args, seed):
    """{method: (seconds, acc15, acc30)} for one image set."""
    out = {}
    t0 = time.perf_counter()
    fast = build_scorer(model, images)
    t_fast_table = time.perf_counter() - t0
    if args.skip_faithful:
        slow = None
    else:
        t0 = time.perf_counter()
        slow = build_scorer(model, images, SolveOptions(faithful=True))
    t_full_table = time.perf_counter() - t0

    def acc(R):
        if R_gt is None:
            return float("nan"), float("nan")
        e = relative_rotation_errors(R, R_gt)
        return accuracy(e, 15.0), accuracy(e, 30.0)

    for name, fn, tt, sc in (
        ("sequential", sequential, t_fast_table, fast),
        ("mst", mst, t_fast_table, fast),
    ):
        t0 = time.perf_counter()
        R = fn(sc).rotations
        out[name] = (tt + time.perf_counter() - t0, *acc(R))
    t0 = time.perf_counter()
    init = mst(fast).rotations
    R = coordinate_ascent(fast, init, torch.Generator().manual_seed(seed)).rotations
    out["coord-asc fast"] = (t_fast_table + time.perf_counter() - t0, *acc(R))
    if slow is None:
        return out
    t0 = time.perf_counter()
    init = mst(slow).rotations
    t_mst = time.perf_counter() - t0
    it = args.faithful_iterations
    t0 = time.perf_counter()
    R = coordinate_ascent(
        slow, init, torch.Generator().manual_seed(seed), faithful=True, iterations=it,
        samples=args.faithful_samples,
    ).rotations
    per_step = (time.perf_counter() - t0) / it
    out["coord-asc faithful"] = (t_full_table + t_mst + 200 * per_step, *acc(R))
    return out


def rendered_set(n: int, trial: int, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """n turntable-band views of held-out test object number `trial` (our renderer)."""
    from relpose_cli.data.images import to_tensor
    from relpose_cli.synthetic import sequences as synthetic
    from relpose_cli.synthetic.objects import list_objects

    objects = list_objects()["test"]
    rng = np.random.default_rng(7919 * trial + n)
    spec = objects[int(rng.integers(len(objects)))]
    imgs, R = synthetic.render_views(spec, n, rng, image_size=size, mode="band")[:2]
    return to_tensor(list(imgs)), torch.as_tensor(R, dtype=torch.float64)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="synthetic")
    p.add_argument("--sizes", default="3,5,10,20")
    p.add_argument("--trials", type=int, default=3)
    p.add_argument("--faithful-iterations", type=int, default=None,
                   help="faithful steps actually run (default 200 synthetic, 2 otherwise)")
    p.add_argument("--faithful-samples", type=int, default=250_000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--skip-faithful", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.model == "synthetic":
        model = SyntheticModel()
    elif args.model == "full":
        from relpose_cli.config import ModelConfig
        from relpose_cli.model.relpose import RelPoseModel

        model = RelPoseModel(ModelConfig(), pretrained_backbone=False).eval()
    else:
        from relpose_cli.model.weights import load_model

        model = load_model(args.model)
    if args.faithful_iterations is None:
        args.faithful_iterations = 200 if args.model == "synthetic" else 2
    sizes = [int(s) for s in args.sizes.split(",")]
    print(f"model={args.model} threads={args.threads} trials={args.trials} "
          f"faithful: {args.faithful_iterations} steps run x {args.faithful_samples} samples, "
          "time extrapolated to 200 steps")
    print(f"{'N':>3} {'method':<20} {'time s':>8} {'Acc@15':>7} {'Acc@30':>7} {'peak MB':>8}")
    for n in sizes:
        rows: dict[str, list] = {}
        for trial in range(args.trials):
            if args.model == "synthetic":
                images, R_gt = synthetic_set(n, 1000 * n + trial)
            elif args.model == "full":
                s = model.image_size
                images = torch.randn(n, 3, s, s, generator=torch.Generator().manual_seed(trial))
                R_gt = None
            else:
                images, R_gt = rendered_set(n, trial, model.image_size)
            with torch.no_grad():
                for k, v in run(model, images, R_gt, args, trial).items():
                    rows.setdefault(k, []).append(v)
        for k, vals in rows.items():
            t, a15, a30 = np.mean(np.array(vals), 0)
            print(f"{n:>3} {k:<20} {t:>8.2f} {100 * a15:>7.1f} {100 * a30:>7.1f} {rss_mb():>8.0f}",
                  flush=True)


if __name__ == "__main__":
    main()
