"""Solve accuracy with automatic boxes vs mask boxes vs the whole image on a posed photo set.

For each N and draw (uniform frames, then seeded random draws: relpose_cli.data.sampling), a
temporary folder outside the repository gets symlinks to the chosen photos and cameras_gt.json;
`relpose solve` (defaults: coordinate ascent, --geometry auto) runs three times on it:
with masks/ (the mask boxes), with `--box auto` and with `--box whole`. Acc@15/30 over all
ordered pairs against cameras_gt.json (inference.pipeline.pairwise_accuracy), then mean and
spread over the draws per N.

`--jitters K` adds K rows of the mask boxes moved at random (`bboxes.json`; side × 1 + N(0, 3 %),
centre + N(0, 2.6 %) of the side in x and y, about how far the automatic boxes sit from the
mask boxes): how much the solve moves with crops that are as good as the masks'.
`--geometry off` scores the learned solve alone.

    python bench/autobox_solve.py ../shared/photos/posed/gold_cape --ns 5,10 --draws 3
    python bench/autobox_solve.py ../shared/photos/posed/gold_cape --ns 10 --draws 8 \
        --jitters 2 --geometry off
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.data.folder import GT_FILE, load_photo_set
from relpose_cli.data.sampling import draws
from relpose_cli.inference.pipeline import pairwise_accuracy

MODES = ("masks", "auto", "whole")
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


def _link_set(src, indices: np.ndarray, dst: Path, with_masks: bool) -> None:
    """dst/images/<chosen photos> (+ dst/masks/<their masks>) and cameras_gt.json, as symlinks."""
    (dst / "images").mkdir(parents=True)
    for k in indices:
        p = src.paths[int(k)]
        (dst / "images" / p.name).symlink_to(p.resolve())
        if with_masks:
            (dst / "masks").mkdir(exist_ok=True)
            mask = src.root / "masks" / (p.stem + ".png")
            (dst / "masks" / mask.name).symlink_to(mask.resolve())
    (dst / GT_FILE).symlink_to((src.root / GT_FILE).resolve())


def _solve(folder: Path, mode: str, gt: dict, geometry: str = "auto") -> dict[float, float]:
    """Run `relpose solve` on folder and score its cams.json against the ground truth."""
    out = folder / "cams.json"
    args = ["solve", str(folder), "--out", str(out), "-q", "--geometry", geometry]
    if mode in ("auto", "whole"):
        args += ["--box", mode]
    res = CliRunner().invoke(app, args)
    if res.exit_code != 0:
        raise SystemExit(f"solve failed on {folder} ({mode}): {res.output}")
    doc = json.loads(out.read_text())
    names = [im["name"] for im in doc["images"]]
    R = np.array([im["R_cam_from_world"] for im in doc["images"]])
    R_gt = np.stack([gt[n].R for n in names])
    return pairwise_accuracy(R, R_gt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="photo set with images/, masks/, cameras_gt.json")
    ap.add_argument("--ns", default="5,10")
    ap.add_argument("--draws", type=int, default=3, help="random draws besides uniform")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jitters", type=int, default=0, help="rows of randomly moved mask boxes")
    ap.add_argument("--geometry", choices=("auto", "off"), default="auto")
    args = ap.parse_args()
    src = load_photo_set(args.folder, masks=args.folder / "masks")
    gt = src.gt or {}
    modes = MODES + tuple(f"jitter {k}" for k in range(args.jitters))
    rows = []
    print("| N | draw | " + " | ".join(f"{m} Acc@15 / 30" for m in modes) + " |")
    print("|---|---|" + "---|" * len(modes))
    for n in (int(v) for v in args.ns.split(",")):
        for label, idx in draws(len(src), n, args.draws, args.seed):
            accs = {}
            for k, mode in enumerate(modes):
                with tempfile.TemporaryDirectory(prefix="relpose-autobox-") as tmp:
                    folder = Path(tmp) / "set"
                    _link_set(src, idx, folder, with_masks=mode == "masks")
                    if mode.startswith("jitter"):
                        rng = np.random.default_rng([args.seed, n, int(idx.sum()), k])
                        boxes = {src.paths[int(i)].name: _jittered(src.boxes[int(i)],
                                                                   src.sizes[int(i)], rng)
                                 for i in idx}
                        (folder / "bboxes.json").write_text(json.dumps(boxes))
                    t0 = time.perf_counter()
                    accs[mode] = _solve(folder, mode, gt, args.geometry)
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
