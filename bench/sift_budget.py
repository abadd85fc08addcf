"""Bench: how much SIFT the geometric engine needs — registration, accuracy and seconds.

Our engine's settings (one shared SIMPLE_RADIAL camera, keypoints inside the object boxes,
exhaustive matching, global mapper) with four SIFT budgets: (max image size, max features,
first octave) = COLMAP's defaults at 1600 px (8192 features, first octave -1: the image is
upsampled once), then first octave 0 at 1600 / 1000 / 800 px. For each set, N and draw (uniform,
then random draws): images registered, Acc@30 over all ordered pairs (identity where
unregistered) and over the registered pairs only, and the seconds of extraction, matching and
mapping with the load average. One JSON line per run.

    python bench/sift_budget.py ../shared/photos/posed/gold_cape /tmp/tt_test/obj0 --ns 5,10,20
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from colmap_paths import timed_pipeline  # noqa: E402  (extract, match, map, timed)
from hybrid_v2 import cell_arguments, geometry_scores, linked_cells  # noqa: E402

from relpose_cli.data.folder import crop_boxes  # noqa: E402
from relpose_cli.inference import colmap_engine as ce  # noqa: E402

BUDGETS = [(1600, 8192, -1), (1600, 8192, 0), (1000, 4096, 0), (800, 4096, 0)]


def run(pycolmap, ps, boxes, size: int, features: int, octave: int):
    """Registered rotations by index and (extract, match, map) seconds."""
    pycolmap.logging.minloglevel = 3
    pycolmap.set_random_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        images, masks = tmp_path / "images", tmp_path / "masks"
        for d in (images, masks):
            d.mkdir()
        names = [f"{k:03d}{p.suffix.lower()}" for k, p in enumerate(ps.paths)]
        for name, p in zip(names, ps.paths, strict=True):
            (images / name).symlink_to(p.resolve())
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_RADIAL"
        if ce._write_masks(masks, names, ps.sizes, boxes):
            reader.mask_path = str(masks)
        ex = pycolmap.FeatureExtractionOptions()
        ex.max_image_size = size
        ex.sift.max_num_features = features
        ex.sift.first_octave = octave
        maps, seconds = timed_pipeline(pycolmap, tmp_path, names, reader, ex, "global", 0)
    best: dict[int, np.ndarray] = {}
    for rec in maps.values():
        posed = {int(im.name[:3]): np.asarray(im.cam_from_world().rotation.matrix())
                 for im in rec.images.values() if im.has_pose}
        if len(posed) > len(best):
            best = posed
    return best, seconds


def main() -> None:
    import pycolmap

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cell_arguments(ap, "5,10,20", 1, reference=False)
    args = ap.parse_args()
    for label_set, n, label, ps in linked_cells(args.folders, args.ns, args.draws):
        boxes = crop_boxes(ps)
        R_gt = np.stack([ps.gt[name].R for name in ps.names])
        for size, features, octave in BUDGETS:
            reg, (te, tm, tmap) = run(pycolmap, ps, boxes, size, features, octave)
            acc, acc_reg = geometry_scores(reg, R_gt)
            print(json.dumps({
                "set": label_set.split("/")[-1], "n": n, "draw": label, "size": size,
                "features": features, "octave": octave, "registered": len(reg),
                "acc30": round(acc, 3), "acc30_registered": acc_reg,
                "s_extract": round(te, 2), "s_match": round(tm, 2), "s_map": round(tmap, 2),
                "load": round(os.getloadavg()[0], 1)}), flush=True)


if __name__ == "__main__":
    main()
