"""Bench: which pycolmap path gives the best rotations on a posed photo set, and at what cost.

For N frames of a set with `cameras_gt.json` (uniform and random draws), runs pycolmap's
pipeline in several configurations and scores every ordered pair's relative rotation against the
ground truth (frames COLMAP does not register keep the identity, as in the paper's protocol):

- mapper: `incremental` (`incremental_mapping`) or `global` (`global_mapping`, GLOMAP);
- masks: keypoints from the whole photo, or only inside the set's `masks/` (COLMAP mask files);
- calibration: one shared SIMPLE_RADIAL camera started at COLMAP's default focal, with or without
  `calibrate_view_graph` (focal from the fundamental matrices) before mapping.

It prints Acc@15 / Acc@30, the registered fraction, the recovered focal against the true one, and
the seconds of extraction, matching and mapping, with the machine's load.

    python bench/colmap_paths.py ../shared/photos/posed/gold_cape --ns 5,10,20 --draws 1
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from relpose_cli.data.folder import load_photo_set
from relpose_cli.data.images import MASK_THRESHOLD, read_mask
from relpose_cli.data.sampling import sample_indices
from relpose_cli.eval.colmap_baseline import rotations_from_registered
from relpose_cli.inference.colmap_engine import run_mapper
from relpose_cli.inference.pipeline import pairwise_accuracy

CONFIGS = [  # (mapper, masks, calibrate)
    ("incremental", False, False),
    ("incremental", True, False),
    ("global", False, False),
    ("global", True, False),
    ("global", True, True),
]


def timed_pipeline(pycolmap, tmp: Path, names: list[str], reader, extraction, mapper: str,
                   seed: int, calibrate: bool = False) -> tuple[dict, tuple[float, float, float]]:
    """One shared camera: extraction of tmp/images (masks as `reader` says), exhaustive matching,
    optionally `calibrate_view_graph`, then the mapper into tmp/sparse -> its reconstructions
    ({} when mapping fails) and the (extract, match, map) seconds."""
    db = tmp / "database.db"
    t0 = time.perf_counter()
    pycolmap.extract_features(db, tmp / "images", image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    t1 = time.perf_counter()
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    if calibrate:
        pycolmap.calibrate_view_graph(db)
    t2 = time.perf_counter()
    out = tmp / "sparse"
    out.mkdir()
    try:
        maps = run_mapper(pycolmap, db, tmp / "images", out, mapper, seed)
    except Exception:  # noqa: BLE001 - a failed reconstruction registers nothing
        maps = {}
    return maps, (t1 - t0, t2 - t1, time.perf_counter() - t2)


def run_config(photo_set, idx, mapper: str, masks: bool, calibrate: bool, max_size: int,
               seed: int) -> dict:
    """One pycolmap reconstruction of the frames `idx` -> scores, focal and timings."""
    import pycolmap

    names = [photo_set.names[i] for i in idx]
    with tempfile.TemporaryDirectory(prefix="relpose-colmap-paths-") as tmp:
        tmp = Path(tmp)
        images, mask_dir = tmp / "images", tmp / "masks"
        images.mkdir()
        mask_dir.mkdir()
        for i, n in zip(idx, names, strict=True):
            (images / n).symlink_to(photo_set.paths[i].resolve())
            if masks:
                m = read_mask(photo_set.root / "masks" / (Path(n).stem + ".png"))
                Image.fromarray(((m > MASK_THRESHOLD) * 255).astype(np.uint8)).save(
                    mask_dir / (n + ".png"))
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_RADIAL"
        if masks:
            reader.mask_path = str(mask_dir)
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = max_size
        maps, (t_extract, t_match, t_map) = timed_pipeline(
            pycolmap, tmp, names, reader, extraction, mapper, seed, calibrate)
    best, focal = {}, None
    for rec in maps.values():
        posed = {im.name: np.asarray(im.cam_from_world().rotation.matrix(), np.float64)
                 for im in rec.images.values() if im.has_pose}
        if len(posed) > len(best):
            best, focal = posed, float(next(iter(rec.cameras.values())).params[0])
    R, ok = rotations_from_registered(names, best)
    R_gt = np.stack([photo_set.gt[n].R for n in names])
    acc = pairwise_accuracy(R, R_gt)
    return {"acc15": acc[15.0], "acc30": acc[30.0], "registered": float(ok.mean()),
            "focal": focal, "extract": t_extract, "match": t_match, "map": t_map}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--ns", default="5,10,20")
    ap.add_argument("--draws", type=int, default=1, help="random draws besides the uniform one")
    ap.add_argument("--max-size", type=int, default=1600, help="SIFT image size (px)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    photo_set = load_photo_set(args.folder)
    if not photo_set.gt:
        raise SystemExit(f"{args.folder} has no cameras_gt.json")
    true_f = float(np.median([g.K[0, 0] for g in photo_set.gt.values()]))
    print(f"{args.folder.name}: {len(photo_set)} photos, true focal {true_f:.0f} px; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores\n")
    print("| N | frames | mapper | masks | calibrate | Acc@15 | Acc@30 | registered | focal "
          "(true) | extract / match / map s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for n in [int(v) for v in args.ns.split(",")]:
        draws = [("uniform", sample_indices(len(photo_set), n, "uniform", args.seed, "u"))]
        draws += [(f"random {k}", sample_indices(len(photo_set), n, "random", args.seed + k,
                                                 "r")) for k in range(args.draws)]
        for label, idx in draws:
            for mapper, masks, calibrate in CONFIGS:
                r = run_config(photo_set, list(idx), mapper, masks, calibrate, args.max_size,
                               args.seed)
                focal = f"{r['focal']:.0f}" if r["focal"] else "–"
                print(f"| {n} | {label} | {mapper} | {'yes' if masks else 'no'} | "
                      f"{'yes' if calibrate else 'no'} | {r['acc15']:.2f} | {r['acc30']:.2f} | "
                      f"{r['registered']:.2f} | {focal} ({true_f:.0f}) | {r['extract']:.1f} / "
                      f"{r['match']:.1f} / {r['map']:.1f} |", flush=True)


if __name__ == "__main__":
    main()
