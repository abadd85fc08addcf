"""Automatic object boxes (relpose_cli.data.autobox) against the boxes of real masks.

For every photo set that has masks, the estimator runs on the images alone (as if there were no
masks) and each box is compared with the mask's box (`mask_box`, threshold 0.4) by IoU. Prints
per set and overall: median / mean IoU, the share of photos below IoU 0.4, guard fallbacks, and
seconds per photo (decode included) with the machine's load average.

    python bench/autobox.py                       # the shared sets, default estimator
    python bench/autobox.py --variants            # also each ingredient on its own
"""

from __future__ import annotations

import argparse
import glob
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from relpose_cli.data import autobox
from relpose_cli.data.folder import load_photo_set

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
    args = ap.parse_args()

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


if __name__ == "__main__":
    main()
