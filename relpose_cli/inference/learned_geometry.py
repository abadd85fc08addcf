"""Learned matches where SIFT stops: a front end's keypoints and matches in COLMAP's database.

`colmap_engine` calls `learned_database` once SIFT's reconstruction leaves photos out. Every
photo is read once, as COLMAP read it (the staged copy: displayed orientation, the size cap),
at most `FrontendConf.resize_max` px, its keypoints kept inside the photo's COLMAP mask. The
pairs with an unregistered photo are matched (`pairs_to_match`); their keypoints are appended
to SIFT's in a copy of SIFT's database and their matches to SIFT's matches of that pair
(JOIN; else a database of the learned features alone, every pair matched). COLMAP's own
verification (`pycolmap.verify_matches` on a pairs file) then gives their two-view geometries,
and the mappers run on it as on SIFT's. Any failure (the wheel missing, a broken weight file,
a photo the matcher fails on) is one warning line and None: SIFT's result stands.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from relpose_cli.inference.frontends import CONFS
from relpose_cli.log import logger

# Learned matches join SIFT's in one database (True), rather than a database of their own with
# every pair matched: see `bench/frontend_bands.py --sets` and docs in the README.
JOIN = True


def pairs_to_match(n: int, registered: Sequence[int], join: bool = True) -> list[tuple[int, int]]:
    """Photo pairs the matcher runs on: those with a photo SIFT left unregistered (join), or
    every pair (a database of the learned matches alone)."""
    done = set(registered)
    return [(a, b) for a in range(n) for b in range(a + 1, n)
            if not join or a not in done or b not in done]


def _read(images: Path, name: str, masks: Path | None, resize_max: int, grid):
    """(grey uint8 at XFeat's grid size, (sx, sy) staged px per grid px, mask at staged size)."""
    with Image.open(images / name) as im:
        grey = im.convert("L")
    w, h = grey.size
    gw, gh = grid(w, h, resize_max)
    small = np.asarray(grey.resize((gw, gh), Image.Resampling.BILINEAR) if (gw, gh) != (w, h)
                       else grey)
    keep = None
    if masks is not None and (masks / f"{name}.png").is_file():
        with Image.open(masks / f"{name}.png") as m:
            keep = np.asarray(m.convert("L")) > 0
    return small, (w / gw, h / gh), keep


def _keypoints_in_mask(xy: np.ndarray, keep: np.ndarray | None) -> np.ndarray:
    """Indices of the keypoints (COLMAP pixels of the mask's image) where the mask is set."""
    if keep is None:
        return np.arange(len(xy))
    h, w = keep.shape
    col = np.clip(np.floor(xy[:, 0]).astype(int), 0, w - 1)
    row = np.clip(np.floor(xy[:, 1]).astype(int), 0, h - 1)
    return np.flatnonzero(keep[row, col])


def _affine(xy: np.ndarray) -> np.ndarray:
    """(K, 2) -> COLMAP's (K, 6) keypoint rows (x, y, a11, a12, a21, a22): unit scale."""
    out = np.zeros((len(xy), 6), np.float32)
    out[:, :2] = xy
    out[:, 2] = out[:, 5] = 1.0
    return out


def learned_database(pycolmap, conf_name: str, source: Path, target: Path, images: Path,
                     masks: Path | None, names: Sequence[str], registered: Sequence[int],
                     seed: int, join: bool | None = None) -> dict | None:
    """Write `target`: `source` (SIFT's database, a camera per image) with the front end's
    keypoints and verified matches (see the module); returns timings and counts, or None after
    one warning when the front end cannot run (`target` is then removed). join: None = JOIN."""
    join = JOIN if join is None else join
    try:
        return _learned_database(pycolmap, conf_name, source, target, images, masks, names,
                                 registered, seed, join)
    except Exception as e:  # noqa: BLE001 - the front end may fail any way; SIFT's result stands
        logger.warning("the learned front end %s failed (%s: %s); keeping SIFT's reconstruction",
                       conf_name, type(e).__name__, e)
        target.unlink(missing_ok=True)
        return None


def _learned_database(pycolmap, conf_name, source, target, images, masks, names, registered,
                      seed, join) -> dict:
    from relpose_cli.inference import frontends
    from relpose_cli.inference.frontends.xfeat import grid_size

    conf = CONFS[conf_name]
    start = time.perf_counter()
    frontend = frontends.load(conf_name)
    loaded = time.perf_counter()
    feats, kept = [], []
    for name in names:
        small, (sx, sy), keep = _read(images, name, masks, conf.resize_max, grid_size)
        f = frontend.features(small)
        f.keypoints = f.keypoints * (sx, sy)  # COLMAP pixels of the staged image
        feats.append(f)
        kept.append(set(_keypoints_in_mask(f.keypoints, keep).tolist()))
    extracted = time.perf_counter()
    pairs = pairs_to_match(len(names), registered, join)
    matches = {}
    for a, b in pairs:
        m = frontend.match(feats[a], feats[b])
        inside = [k for k, (i, j) in enumerate(m) if i in kept[a] and j in kept[b]]
        matches[a, b] = m[inside]
    matched = time.perf_counter()
    verify = _write(pycolmap, source, target, names, feats, matches, join)
    pairs_file = target.with_suffix(".pairs.txt")
    pairs_file.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in verify))
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    verification.compute_relative_pose = True  # the pair's rotation (its default: False)
    pycolmap.verify_matches(target, pairs_file, verification)
    done = time.perf_counter()
    return {"frontend": conf_name, "pairs": len(pairs), "load_s": loaded - start,
            "extract_s": extracted - loaded, "match_s": matched - extracted,
            "verify_s": done - matched,
            "matches": int(sum(len(m) for m in matches.values()))}


def _write(pycolmap, source: Path, target: Path, names: Sequence[str], feats, matches: dict,
           join: bool) -> list[tuple[int, int]]:
    """`target` as `source` (copied when joining, else its images and cameras alone) with the
    learned keypoints appended (or alone) and the matches of `matches`' pairs, their old
    two-view geometries deleted so that verification runs on them again; returns the pairs
    that have matches to verify."""
    from relpose_cli.inference.colmap_images import share_cameras

    if join:
        shutil.copyfile(source, target)
    else:
        src = pycolmap.Database.open(source)
        try:
            count = src.num_images()
        finally:
            src.close()
        share_cameras(pycolmap, source, target, list(range(count)))
    db = pycolmap.Database.open(target)
    try:
        by_name = {im.name: im.image_id for im in db.read_all_images()}
        offsets, written = [], []
        for name, f in zip(names, feats, strict=True):
            image_id = by_name[name]
            old = db.read_keypoints(image_id) if join and db.exists_keypoints(image_id) else None
            offsets.append(0 if old is None else len(old))
            rows = _affine(f.keypoints)
            if old is not None:
                db.update_keypoints(image_id, np.concatenate([old[:, :6].astype(np.float32),
                                                              rows]))
            else:
                db.write_keypoints(image_id, rows)
        for (a, b), m in matches.items():
            ia, ib = by_name[names[a]], by_name[names[b]]
            new = (m + (offsets[a], offsets[b])).astype(np.uint32)
            if join and db.exists_matches(ia, ib):
                new = np.concatenate([db.read_matches(ia, ib).astype(np.uint32), new])
                db.delete_matches(ia, ib)
            if join and db.exists_two_view_geometry(ia, ib):
                db.delete_two_view_geometry(ia, ib)
            if len(new):
                db.write_matches(ia, ib, new)
                written.append((a, b))
    finally:
        db.close()
    return written


def two_view_rotations(pycolmap, database: Path) -> dict[tuple[str, str], tuple]:
    """{(name1, name2): (R_cam2_from_cam1 (3, 3) or None, inliers, configuration name)} of the
    database's verified two-view geometries (a rotation where verification computed one)."""
    db = pycolmap.Database.open(database)
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        out = {}
        for pair_id, g in zip(*db.read_two_view_geometries(), strict=True):
            i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
            pose = g.cam2_from_cam1
            R = None if pose is None else np.asarray(pose.rotation.matrix(), np.float64)
            config = pycolmap.TwoViewGeometryConfiguration(int(g.config)).name
            out[names[i1], names[i2]] = (R, len(g.inlier_matches), config)
    finally:
        db.close()
    return out
