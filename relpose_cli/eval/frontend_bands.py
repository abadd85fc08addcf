"""Front ends compared by band of the true relative angle, and the two ways to use learned matches.

`pair_bands`: on a posed set (images/, cameras_gt.json), photo pairs drawn in each band of true
relative angle (BANDS); each front end's matches verified by COLMAP with the true intrinsics
(`TwoViewGeometryOptions.compute_relative_pose`), so its two-view rotation is COLMAP's own; a
pair with fewer than MIN_INLIERS inliers, or no rotation, counts as wrong. SIFT is COLMAP's
(extraction at most 1000 px, the pairs matched from a pairs file); a learned front end is
`learned_geometry.learned_database` on the same photos and pairs, without SIFT's matches.
Seconds a photo (extraction) and a pair (matching and verification) come with it.

`set_variants`: N photos of a set reconstructed by `colmap_engine.reconstruct` with SIFT alone,
with the learned matches joined to SIFT's (the default, `learned_geometry.JOIN`), and with a
database of the learned matches alone on every pair: registrations, Acc@15 / Acc@30 over the
registered photos' pairs, and the learned step's seconds.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

BANDS = ((0.0, 45.0), (45.0, 90.0), (90.0, 180.01))
MIN_INLIERS = 15  # the rule: a pair with fewer inliers counts as wrong


def angle(M: np.ndarray) -> float:
    """The rotation angle of M in degrees."""
    return math.degrees(math.acos(float(np.clip((np.trace(M) - 1) / 2, -1, 1))))


def draw_pairs(R: Sequence[np.ndarray], per_band: int, seed: int
               ) -> list[tuple[int, int, int]]:
    """(band, a, b) pairs, at most per_band a band, drawn at random among all pairs."""
    rng = np.random.default_rng(seed)
    out = []
    pairs = [(a, b) for a in range(len(R)) for b in range(a + 1, len(R))]
    for band, (lo, hi) in enumerate(BANDS):
        inside = [(a, b) for a, b in pairs if lo <= angle(R[b] @ R[a].T) < hi]
        for k in rng.permutation(len(inside))[:per_band]:
            out.append((band, *inside[k]))
    return out


def _sift(pycolmap, database: Path, images: Path, names, pairs_file: Path) -> dict:
    """COLMAP's SIFT on `names` and the pairs of `pairs_file`, verified with poses -> seconds."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = 1000
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    pycolmap.extract_features(database, images, image_names=list(names),
                              camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    t1 = time.perf_counter()
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = pairs_file
    verification = pycolmap.TwoViewGeometryOptions()
    verification.compute_relative_pose = True
    verification.ransac.random_seed = 0
    pycolmap.match_image_pairs(database, pairing_options=pairing,
                               verification_options=verification, device=pycolmap.Device.cpu)
    return {"extract_s": t1 - t0, "match_s": time.perf_counter() - t1}


def pair_bands(folder: Path, frontends: Sequence[str], photos: int, per_band: int,
               seed: int = 0) -> list[dict]:
    """One row per (front end, band): pairs, Acc@15, Acc@30, median inliers, s/photo, s/pair."""
    import pycolmap

    from relpose_cli.data.folder import load_photo_set
    from relpose_cli.inference.colmap_images import stage_images, write_images
    from relpose_cli.inference.learned_geometry import learned_database, two_view_rotations

    ps = load_photo_set(folder, box="whole")
    keep = [int(k) for k in np.linspace(0, len(ps), photos, endpoint=False)]
    keep = [k for k in keep if ps.names[k] in (ps.gt or {})]
    R = [ps.gt[ps.names[k]].R for k in keep]
    drawn = draw_pairs(R, per_band, seed)
    used = sorted({k for _, a, b in drawn for k in (a, b)})
    rows = []
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3
    try:
        with tempfile.TemporaryDirectory(prefix="relpose-bands-") as tmp:
            tmp_path = Path(tmp)
            images = tmp_path / "images"
            images.mkdir()
            paths = [ps.paths[keep[k]] for k in used]
            sizes = [ps.sizes[keep[k]] for k in used]
            staged = stage_images(images, paths, sizes, [ps.orientations[keep[k]] for k in used],
                                  list(range(len(used))), 1000)
            cameras = []
            for k, (w, h), (sx, sy) in zip(used, staged.sizes, staged.scales, strict=True):
                K = ps.gt[ps.names[keep[k]]].K
                cam = pycolmap.Camera.create_from_model_name(
                    pycolmap.INVALID_CAMERA_ID, "PINHOLE", 1.0, w, h)
                cam.params = [K[0, 0] / sx, K[1, 1] / sy, K[0, 2] / sx, K[1, 2] / sy]
                cam.has_prior_focal_length = True
                cameras.append(cam)
            base = tmp_path / "cameras.db"
            write_images(pycolmap, base, staged.names, cameras, range(len(used)))
            local = {k: i for i, k in enumerate(used)}
            pairs = [(local[a], local[b]) for _, a, b in drawn]
            pairs_file = tmp_path / "pairs.txt"
            pairs_file.write_text("".join(f"{staged.names[a]} {staged.names[b]}\n"
                                          for a, b in pairs))
            for fe in ["sift", *frontends]:
                db = tmp_path / f"{fe}.db"
                if fe == "sift":
                    db.write_bytes(base.read_bytes())
                    stats = _sift(pycolmap, db, images, staged.names, pairs_file)
                else:
                    stats = learned_database(pycolmap, fe, base, db, images, None,
                                             staged.names, [], 0, join=False, pairs=pairs)
                    if stats is None:
                        continue
                    stats["match_s"] = stats["match_s"] + stats["verify_s"]
                found = two_view_rotations(pycolmap, db)
                rows += _band_rows(fe, folder.name, drawn, pairs, staged.names, R, found,
                                   stats["extract_s"] / len(used), stats["match_s"] / len(pairs))
    finally:
        pycolmap.logging.minloglevel = level
    return rows


def _band_rows(fe, set_name, drawn, pairs, names, R, found, per_photo, per_pair) -> list[dict]:
    rows = []
    for band, (lo, hi) in enumerate(BANDS):
        errors, inliers = [], []
        for (b_, a, b), (ia, ib) in zip(drawn, pairs, strict=True):
            if b_ != band:
                continue
            got = found.get((names[ia], names[ib]))
            ok = got is not None and got[0] is not None and got[1] >= MIN_INLIERS
            errors.append(angle(got[0].T @ (R[b] @ R[a].T)) if ok else 180.0)
            inliers.append(0 if got is None else got[1])
        if errors:
            e = np.asarray(errors)
            rows.append({"set": set_name, "frontend": fe, "band": f"{lo:.0f}-{min(hi, 180):.0f}",
                         "pairs": len(e), "acc15": float(np.mean(e < 15)),
                         "acc30": float(np.mean(e < 30)),
                         "inliers": float(np.median(inliers)),
                         "s_photo": per_photo, "s_pair": per_pair})
    return rows


def set_variants(folder: Path, n: int, frontend: str, seed: int = 0) -> list[dict]:
    """N evenly spaced photos of the set: SIFT alone, the learned matches joined to SIFT's, and
    the learned matches alone (every pair) -> a row each."""
    from relpose_cli.data.folder import load_photo_set
    from relpose_cli.inference import learned_geometry
    from relpose_cli.inference.colmap_engine import reconstruct

    ps = load_photo_set(folder, box="whole")
    keep = [int(k) for k in np.linspace(0, len(ps), n, endpoint=False)]
    paths = [ps.paths[k] for k in keep]
    sizes = [ps.sizes[k] for k in keep]
    truth = [ps.gt[ps.names[k]].R for k in keep]
    rows = []
    for label, fe, join in (("sift", None, True), ("joined", frontend, True),
                            ("separate", frontend, False)):
        old = learned_geometry.JOIN
        learned_geometry.JOIN = join
        try:
            t = time.perf_counter()
            rec = reconstruct(paths, sizes, orientations=[ps.orientations[k] for k in keep],
                              seed=seed, frontend=fe)
            seconds = time.perf_counter() - t
        finally:
            learned_geometry.JOIN = old
        reg = sorted(rec.rotations)
        e = np.array([angle((rec.rotations[b] @ rec.rotations[a].T).T @ (truth[b] @ truth[a].T))
                      for a in reg for b in reg if a < b])
        all_pairs = n * (n - 1) / 2
        rows.append({"set": folder.name, "n": n, "variant": label, "registered": len(reg),
                     "mapper": rec.mapper, "acc15": float(np.sum(e < 15) / all_pairs),
                     "acc30": float(np.sum(e < 30) / all_pairs),
                     "acc30_registered": float(np.mean(e < 30)) if len(e) else float("nan"),
                     "seconds": seconds, "learned_s": rec.learned.get("total_s", 0.0),
                     "learned_pairs": rec.learned.get("pairs", 0)})
    return rows
