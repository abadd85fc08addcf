"""Automatic object boxes (relpose_cli.data.autobox) against mask boxes, and what they do to
the solve.

Boxes: for every photo set that has masks, the estimator runs on the images alone (as if there
were no masks) and each box is compared with the mask's box (`mask_box`, threshold 0.4) by IoU.
Prints per set and overall: median / mean IoU, the share of photos below IoU 0.4, guard
fallbacks, and seconds per photo (decode included) with the machine's load average.

Solve (`--solve SET`): for each N and draw (uniform, then seeded random draws), a temporary
folder gets symlinks to the chosen photos and cameras_gt.json; `relpose solve` runs with masks/
(the mask boxes), with `--box auto` and with `--box whole`; Acc@15/30 over all ordered pairs,
then mean and spread over the draws. `--jitters K` adds K rows of the mask boxes moved at random
(side x 1 + N(0, 3 %), centre + N(0, 2.6 %) of the side): how much the solve moves with crops as
good as the masks'. `--geometry off` scores the learned solve alone.

    python bench/autobox.py                       # the shared sets, default estimator
    python bench/autobox.py --variants            # also each ingredient on its own
    python bench/autobox.py --solve ../shared/photos/posed/gold_cape --ns 5,10 --draws 8 --jitters 2
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import link_set, machine_load, solve_and_score  # noqa: E402

from relpose_cli.data import autobox  # noqa: E402
from relpose_cli.data.folder import load_photo_set  # noqa: E402
from relpose_cli.data.sampling import draws  # noqa: E402

PHOTOS = Path(__file__).resolve().parents[2] / "shared" / "photos"
DEFAULT_SETS = (
    sorted(glob.glob(str(PHOTOS / "co3d_subset" / "*" / "*")))
    + [str(PHOTOS / "raydiffusion_examples" / s) for s in ("robot", "espresso", "human-toy")]
    + [str(PHOTOS / "posed" / "gold_cape")]
)

Boxes = list[tuple[float, float, float, float] | None]


def _whole(smalls: list[autobox.SmallImage]) -> Boxes:
    return [(0.0, 0.0, float(s.width), float(s.height)) for s in smalls]


def _centre(smalls: list[autobox.SmallImage]) -> Boxes:
    m = autobox.RECT_MARGIN
    return [(m * s.width, m * s.height, (1 - m) * s.width, (1 - m) * s.height) for s in smalls]


def _grabcut_rect(smalls: list[autobox.SmallImage]) -> Boxes:
    out: Boxes = []
    for s in smalls:
        b = autobox.grabcut_centre_box(s.pixels)
        out.append(None if b is None else s.to_full(b))
    return out


def _colour_prior(smalls: list[autobox.SmallImage]) -> Boxes:
    priors = autobox.colour_prior([s.pixels for s in smalls])
    out: Boxes = []
    for s, p in zip(smalls, priors, strict=True):
        b = autobox.grabcut_prior_box(s.pixels, p)
        out.append(None if b is None else s.to_full(b))
    return out


def _combined_no_guard(smalls: list[autobox.SmallImage]) -> Boxes:
    return autobox.estimate_boxes(smalls)


VARIANTS: dict[str, Callable[[list[autobox.SmallImage]], Boxes]] = {
    "whole image": _whole,
    "centre rectangle": _centre,
    "GrabCut from centre rect": _grabcut_rect,
    "GrabCut from set colour prior": _colour_prior,
    "combined, no guard": _combined_no_guard,
}


def _ious(boxes: Boxes, truth: list, sizes: list[tuple[int, int]]) -> np.ndarray:
    """IoU of each box with its mask box; None counts as the whole image."""
    out = []
    for b, t, (w, h) in zip(boxes, truth, sizes, strict=True):
        out.append(autobox.iou(b if b is not None else (0, 0, w, h), t))
    return np.asarray(out)


def _row(name: str, v: np.ndarray, fallbacks: int | str, secs: float) -> str:
    return (f"| {name} | {len(v)} | {np.median(v):.3f} | {v.mean():.3f} | {v.min():.2f} | "
            f"{100 * np.mean(v < 0.4):.1f} | {fallbacks} | {secs:.3f} |")


def _header(title: str) -> None:
    print(f"\n{title}\n")
    print("| set | photos | median IoU | mean IoU | min | % < 0.4 | whole fallbacks | s/photo |")
    print("|---|---|---|---|---|---|---|---|")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sets", nargs="*", default=DEFAULT_SETS, help="photo sets with masks/")
    ap.add_argument("--side", type=int, default=autobox.WORK_SIDE, help="working size (px)")
    ap.add_argument("--variants", action="store_true", help="also each ingredient alone")
    ap.add_argument("--solve", type=Path, help="instead: solve accuracy by box source on this "
                    "posed set (images/, masks/, cameras_gt.json)")
    ap.add_argument("--ns", default="5,10", help="--solve: comma-separated N")
    ap.add_argument("--draws", type=int, default=3, help="--solve: random draws besides uniform")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jitters", type=int, default=0,
                    help="--solve: rows of randomly moved mask boxes")
    ap.add_argument("--geometry", choices=("auto", "off"), default="auto")
    args = ap.parse_args()
    if args.solve is not None:
        solve_study(args)
        return

    data = []
    for folder in args.sets:
        ps = load_photo_set(folder, masks=Path(folder) / "masks")
        data.append((folder, ps))
    load0 = os.getloadavg()

    _header(f"default estimator (`auto_boxes`, working size {args.side} px, guard on)")
    every, total_t, total_n, total_fb = [], 0.0, 0, 0
    for folder, ps in data:
        t0 = time.perf_counter()
        boxes, sources = autobox.auto_boxes(ps.paths, side=args.side)
        dt = time.perf_counter() - t0
        v = _ious(boxes, ps.boxes, ps.sizes)
        fb = sources.count("whole")
        every.append(v)
        total_t, total_n, total_fb = total_t + dt, total_n + len(v), total_fb + fb
        print(_row(Path(folder).name, v, fb, dt / len(v)))
    print(_row("**all**", np.concatenate(every), total_fb, total_t / total_n))
    load1 = os.getloadavg()
    print(f"\nload average (1 min) before / after: {load0[0]:.2f} / {load1[0]:.2f} on "
          f"{os.cpu_count()} CPUs")

    if args.variants:
        print("\n(variants: no guard; a missing box counts as the whole image)")
        _header("each ingredient alone, over all sets")
        for name, fn in VARIANTS.items():
            vals, t, n = [], 0.0, 0
            for _, ps in data:
                t0 = time.perf_counter()
                smalls = [autobox.read_small(p, args.side) for p in ps.paths]
                boxes = fn(smalls)
                t += time.perf_counter() - t0
                n += len(ps)
                vals.append(_ious(boxes, ps.boxes, ps.sizes))
            print(_row(name, np.concatenate(vals), "-", t / n))


SOLVE_MODES = ("masks", "auto", "whole")
JITTER_SCALE, JITTER_SHIFT = 0.03, 0.026


def _jittered(box, size: tuple[int, int], rng: np.random.Generator) -> list[float]:
    """A box moved and scaled at random (see the module's docstring), clipped to the photo."""
    x1, y1, x2, y2 = (float(v) for v in box)
    w, h = x2 - x1, y2 - y1
    s = 1 + rng.normal(0, JITTER_SCALE)
    cx = (x1 + x2) / 2 + rng.normal(0, JITTER_SHIFT) * w
    cy = (y1 + y2) / 2 + rng.normal(0, JITTER_SHIFT) * h
    w, h = w * s, h * s
    return [max(0.0, cx - w / 2), max(0.0, cy - h / 2), min(size[0], cx + w / 2),
            min(size[1], cy + h / 2)]


def solve_study(args: argparse.Namespace) -> None:
    """Solve accuracy with mask, automatic and whole-image boxes (and moved mask boxes)."""
    src = load_photo_set(args.solve, masks=args.solve / "masks")
    gt = src.gt or {}
    modes = SOLVE_MODES + tuple(f"jitter {k}" for k in range(args.jitters))
    rows = []
    print(machine_load() + "\n")
    print("| N | draw | " + " | ".join(f"{m} Acc@15 / 30" for m in modes) + " |")
    print("|---|---|" + "---|" * len(modes))
    for n in (int(v) for v in args.ns.split(",")):
        for label, idx in draws(len(src), n, args.draws, args.seed):
            accs = {}
            for k, mode in enumerate(modes):
                with tempfile.TemporaryDirectory(prefix="relpose-autobox-") as tmp:
                    folder = Path(tmp) / "set"
                    link_set(src, idx, folder, with_masks=mode == "masks")
                    if mode.startswith("jitter"):
                        rng = np.random.default_rng([args.seed, n, int(idx.sum()), k])
                        boxes = {src.paths[int(i)].name: _jittered(src.boxes[int(i)],
                                                                   src.sizes[int(i)], rng)
                                 for i in idx}
                        (folder / "bboxes.json").write_text(json.dumps(boxes))
                    t0 = time.perf_counter()
                    accs[mode] = solve_and_score(
                        folder, gt, ["--geometry", args.geometry]
                        + (["--box", mode] if mode in ("auto", "whole") else []),
                        f"{folder} ({mode})")
                    accs[mode]["s"] = time.perf_counter() - t0
            rows.append((n, accs))
            print(f"| {n} | {label} | " + " | ".join(
                f"{100 * accs[m][15.0]:.1f} / {100 * accs[m][30.0]:.1f}" for m in modes) + " |",
                flush=True)
    print("\nmean ± standard deviation over draws (Acc@30, %):\n")
    moved = [m for m in modes if m.startswith("jitter")]
    print("| N | draws | " + " | ".join(modes) + " | auto − masks | auto − whole |"
          + "".join(f" {m} − masks |" for m in moved))
    print("|---|---|" + "---|" * (len(modes) + 2 + len(moved)))
    for n in sorted({r[0] for r in rows}):
        a = {m: np.array([100 * r[1][m][30.0] for r in rows if r[0] == n]) for m in modes}
        cells = [f"{a[m].mean():.1f} ± {a[m].std():.1f}" for m in modes]
        d_mask, d_whole = (a["auto"] - a["masks"]).mean(), (a["auto"] - a["whole"]).mean()
        print(f"| {n} | {len(a['auto'])} | " + " | ".join(cells)
              + f" | {d_mask:+.1f} | {d_whole:+.1f} |"
              + "".join(f" {(a[m] - a['masks']).mean():+.1f} |" for m in moved))


if __name__ == "__main__":
    main()
