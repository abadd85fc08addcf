"""Solve accuracy with automatic boxes vs mask boxes vs the whole image on a posed photo set.

For each N and draw (uniform frames, then seeded random draws: relpose_cli.data.sampling), a
temporary folder outside the repository gets symlinks to the chosen photos and cameras_gt.json;
`relpose solve` (defaults: coordinate ascent, --geometry auto) runs three times on it:
with masks/ (the mask boxes), with `--box auto` and with `--box whole`. Acc@15/30 over all
ordered pairs against cameras_gt.json (inference.pipeline.pairwise_accuracy), then mean and
spread over the draws per N.

    python bench/autobox_solve.py ../shared/photos/posed/gold_cape --ns 5,10 --draws 3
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


def _solve(folder: Path, mode: str, gt: dict) -> dict[float, float]:
    """Run `relpose solve` on folder and score its cams.json against the ground truth."""
    out = folder / "cams.json"
    args = ["solve", str(folder), "--out", str(out), "-q"]
    if mode != "masks":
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
    args = ap.parse_args()
    src = load_photo_set(args.folder, masks=args.folder / "masks")
    gt = src.gt or {}
    rows = []
    print("| N | draw | " + " | ".join(f"{m} Acc@15 / 30" for m in MODES) + " |")
    print("|---|---|" + "---|" * len(MODES))
    for n in (int(v) for v in args.ns.split(",")):
        for label, idx in draws(len(src), n, args.draws, args.seed):
            accs = {}
            for mode in MODES:
                with tempfile.TemporaryDirectory(prefix="relpose-autobox-") as tmp:
                    folder = Path(tmp) / "set"
                    _link_set(src, idx, folder, with_masks=mode == "masks")
                    t0 = time.perf_counter()
                    accs[mode] = _solve(folder, mode, gt)
                    accs[mode]["s"] = time.perf_counter() - t0
            rows.append((n, accs))
            print(f"| {n} | {label} | " + " | ".join(
                f"{100 * accs[m][15.0]:.1f} / {100 * accs[m][30.0]:.1f}" for m in MODES) + " |",
                flush=True)
    print("\nmean ± standard deviation over draws (Acc@30, %):\n")
    print("| N | draws | " + " | ".join(MODES) + " | auto − masks | auto − whole |")
    print("|---|---|" + "---|" * (len(MODES) + 2))
    for n in sorted({r[0] for r in rows}):
        a = {m: np.array([100 * r[1][m][30.0] for r in rows if r[0] == n]) for m in MODES}
        cells = [f"{a[m].mean():.1f} ± {a[m].std():.1f}" for m in MODES]
        d_mask, d_whole = (a["auto"] - a["masks"]).mean(), (a["auto"] - a["whole"]).mean()
        print(f"| {n} | {len(a['auto'])} | " + " | ".join(cells)
              + f" | {d_mask:+.1f} | {d_whole:+.1f} |")


if __name__ == "__main__":
    main()
