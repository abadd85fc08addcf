"""Score a returned checkpoint against the bundled model, and say whether to bundle it.

    python bench/compare_checkpoints.py NEW.pt [MORE.pt ...] [--against bundled] \
        [--val cache/d17_val] [--test cache/d17_test] \
        [--photos ../shared/photos/posed/gold_cape] [--ns 5,10] [--draws 3] [--pairs 600]

1. Pairwise top-1 on the same random view pairs of a validation and a test render cache for
   every checkpoint (argmax over the 36,864-rotation grid, `trainer.evaluate_pairs`, seed
   `--seed`): Acc@15 / Acc@30, Acc@30 per band of the true relative rotation, median error and
   the mean NLL of the ground truth's grid cell.
   A cache folder that is missing is rendered first with the command RESULTS.md records for it
   (`cache/d17_val`, `cache/d17_test`; about a minute each on 2 cores); `none` skips one.
2. The learned-only solve (`relpose solve --geometry off`, the set's masks) of a posed photo set
   for each N of `--ns`, uniform frames and `--draws` random draws: Acc@15 / Acc@30 over all
   ordered pairs, and their mean over the draws.
3. The verdict: bundle NEW only if it is better than `--against` on validation in every band
   (Acc@30 of 0-45°, 45-90° and 90-180°). The other numbers are printed to be read beside it.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import by_baseline, link_set, solve_and_score  # noqa: E402

from relpose_cli.geometry.so3_grid import healpix_grid  # noqa: E402
from relpose_cli.model.weights import load_model  # noqa: E402
from relpose_cli.train.data import cache_trunk, load_render_cache  # noqa: E402
from relpose_cli.train.trainer import evaluate_pairs  # noqa: E402

# the commands RESULTS.md records for the caches of its later stages ("d17"), less --depth, which
# the renderer no longer has: the images and rotations are the same without it (checked)
RENDER = {
    "d17_val": "--split val --sequences 96 --views 6 --size 160 --seed 31 --sphere 0.2 "
               "--mesh-fraction 0.5 --shard-size 32 --workers 2",
    "d17_test": "--split test --sequences 128 --views 6 --size 160 --seed 32 --sphere 0.2 "
                "--mesh-fraction 0.5 --shard-size 32 --workers 2",
}
PHOTOS = ROOT.parent / "shared" / "photos" / "posed" / "gold_cape"


def band_lines(m: dict, keys: dict[str, str], header: bool) -> list[str]:
    """Markdown lines of one `evaluate_pairs(..., per_pair=True)` result: Acc@15 / Acc@30, Acc@30
    per baseline band, median error and NLL after the `keys` columns (name -> value); with the
    table's header first when `header`."""
    bands = by_baseline(m["errors"], m["baselines"])
    lines = []
    if header:
        lines.append("| " + " | ".join(keys) + " | Acc@15 | Acc@30 | "
                     + " | ".join(f"Acc@30 {b}" for b in bands) + " | median error | NLL |")
        lines.append("|---" * (len(keys) + 2 + len(bands) + 2) + "|")
    cells = " | ".join(f"{bands[b]['acc30']:.3f}" for b in bands)
    lines.append("| " + " | ".join(keys.values()) + f" | {m['acc15']:.3f} | {m['acc30']:.3f} | "
                 f"{cells} | {m['median_err']:.0f}° | {m['nll']:.2f} |")
    return lines


def ensure_cache(folder: str) -> Path:
    """The render cache `folder`, rendered first with its recorded command when missing."""
    path = Path(folder)
    if any(path.glob("*.npz")):
        return path
    if path.name not in RENDER:
        raise SystemExit(f"no render cache at {path}, and no recorded command to render it")
    cmd = [sys.executable, "-m", "relpose_cli.synthetic.sequences", "--out", str(path),
           "--quiet", *RENDER[path.name].split()]
    print(f"rendering {path}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    path_var = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=path_var)
    subprocess.run(cmd, check=True, env=env)
    return path


def score_caches(names: list[str], caches: dict[str, str], pairs: int, seed: int,
                 device: torch.device) -> dict:
    """{cache label: {checkpoint: evaluate_pairs result}}, printing one band table per cache."""
    grid = healpix_grid(3)
    results: dict = {}
    for label, folder in caches.items():
        path = ensure_cache(folder)
        bank = load_render_cache(path)
        print(f"\n### {label}: `{path}`, {pairs} pairs (seed {seed}), the same for every "
              f"checkpoint\n")
        first, results[label] = True, {}
        for w in names:
            model = load_model(None if w == "bundled" else w).to(device)
            with torch.no_grad():
                cache_trunk(bank, model.backbone.trunk, model.image_size,
                            device=None if device.type == "cpu" else device)
                m = evaluate_pairs(model, bank, pairs, grid, seed=seed, per_pair=True)
                print("\n".join(band_lines(m, {"checkpoint": w}, first)), flush=True)
                first = False
                results[label][w] = m
    return results


def score_photos(names: list[str], folder: Path, ns: list[int], n_draws: int, seed: int) -> dict:
    """{checkpoint: {N: [(draw, acc15, acc30)]}} of the learned-only solve, printing a table."""

    from relpose_cli.data.folder import load_photo_set
    from relpose_cli.data.sampling import draws

    src = load_photo_set(folder)
    with_masks = (folder / "masks").is_dir()
    out: dict = {w: {} for w in names}
    print(f"\n### `{folder}`: learned only (`relpose solve --geometry off`"
          f"{', with masks' if with_masks else ''}), Acc@15 / Acc@30 (%) over all ordered pairs"
          "\n")
    print("| checkpoint | N | " + " | ".join(lab for lab, _ in draws(len(src), ns[0], n_draws,
                                                                        seed)) + " | mean |")
    print("|---|---|" + "---|" * (n_draws + 2))
    for n in ns:
        for w in names:
            cells = []
            for label, idx in draws(len(src), n, n_draws, seed):
                with tempfile.TemporaryDirectory(prefix="relpose-compare-") as tmp:
                    cell = Path(tmp) / "set"
                    link_set(src, idx, cell, with_masks)
                    acc = solve_and_score(
                        cell, src.gt, ["--geometry", "off"]
                        + ([] if w == "bundled" else ["--weights", w]), f"{label} N={n} ({w})")
                cells.append((label, 100 * acc[15.0], 100 * acc[30.0]))
            out[w][n] = cells
            mean15, mean30 = np.mean([c[1] for c in cells]), np.mean([c[2] for c in cells])
            print(f"| {w} | {n} | " + " | ".join(f"{a:.1f} / {b:.1f}" for _, a, b in cells)
                  + f" | {mean15:.1f} / {mean30:.1f} |", flush=True)
    return out


def verdict(val: dict, new: str, against: str) -> tuple[bool, list[str]]:
    """Whether `new` beats `against` in Acc@30 in every band of the validation pairs."""
    a = by_baseline(val[against]["errors"], val[against]["baselines"])
    b = by_baseline(val[new]["errors"], val[new]["baselines"])
    lines, better = [], True
    for (band, ra), rb in zip(a.items(), b.values(), strict=True):
        ok = rb["acc30"] > ra["acc30"]
        better &= ok
        lines.append(f"  {band}: Acc@30 {rb['acc30']:.3f} vs {ra['acc30']:.3f} "
                     f"({'better' if ok else 'not better'})")
    return better, lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("weights", nargs="+", help="the checkpoint(s) to score (the first decides)")
    ap.add_argument("--against", default="bundled", help="checkpoint to beat (bundled: ours)")
    ap.add_argument("--val", default="cache/d17_val", help="validation render cache, or none")
    ap.add_argument("--test", default="cache/d17_test", help="test render cache, or none")
    ap.add_argument("--photos", default=str(PHOTOS), help="posed photo set, or none")
    ap.add_argument("--ns", default="5,10", help="comma-separated N of the photo solves")
    ap.add_argument("--draws", type=int, default=3, help="random draws besides uniform")
    ap.add_argument("--pairs", type=int, default=600)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="where the pairwise scoring runs")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    names = [args.against] + [w for w in args.weights if w != args.against]
    caches = {k: v for k, v in (("validation", args.val), ("test", args.test)) if v != "none"}
    print(f"# {args.weights[0]} against {args.against}\n\nload average "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; device {args.device}")
    scores = score_caches(names, caches, args.pairs, args.seed, torch.device(args.device))
    if args.photos != "none":
        score_photos(names, Path(args.photos), [int(n) for n in args.ns.split(",")],
                     args.draws, args.seed)
    if "validation" in scores:
        ok, lines = verdict(scores["validation"], args.weights[0], args.against)
        print(f"\n**{'bundle it' if ok else 'do not bundle'}**: {args.weights[0]} is "
              f"{'' if ok else 'not '}better than {args.against} on validation in every band")
        print("\n".join(lines))


if __name__ == "__main__":
    main()
