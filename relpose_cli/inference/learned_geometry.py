"""Learned matches where SIFT stops: a front end's keypoints and matches in COLMAP's database.

`colmap_engine` calls `remap` where SIFT's reconstruction registers at least two photos but
not all. Every photo is read once, as COLMAP read it (the staged copy: displayed orientation,
the size cap), at the front end's `input_size` (at most `FrontendConf.resize_max` px), its
keypoints kept inside the photo's COLMAP mask (`colmap_engine._write_masks`), with COLMAP's
0.5-px pixel-centre offset. Each unregistered photo's SHORTLIST best partners (`shortlist`
of `pairs_to_match`) are matched (photos and pairs in a pool of threads, `_in_pool`); their
keypoints are appended to SIFT's in a copy of SIFT's
database and their matches to SIFT's of that pair (JOIN; else a database of the learned
features alone). COLMAP's own verification (`pycolmap.verify_matches` on a pairs file) gives
their two-view geometries, the incremental mapper runs on them, and its result is kept where
it `agrees` with SIFT's cameras and registers more. Any failure (the wheel missing, a broken
weight file, a photo the matcher fails on) is one warning line: SIFT's result stands.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from PIL import Image

from relpose_cli.log import logger

# Learned matches join SIFT's in one database (True), rather than a database of their own with
# every pair matched (a second reconstruction). On four 4-view renders (tests/scenes.py
# `faces_scene`, three views 10° apart that SIFT registers, a fourth 60° on) joined matches
# registered the fourth view twice, both right (max pair error 2.8° and 1.6°), and left it out
# twice; a second reconstruction registered it four times, twice wrong (18.9°, 91.1°), and
# matched twice the pairs (1.8-3.1 s against 2.6-5.2 s). `bench/battery.py bands --sets-n`
# measures both on posed sets.
JOIN = True
# A reconstruction on the learned matches is kept only where it registers every photo SIFT's
# did, their relative rotations within AGREE_DEG of SIFT's (the floor: SIFT's cameras stand),
# and more photos. Where SIFT registers fewer than two photos the front end does not run: on
# the robot sample (8 renders on noise backgrounds, SIFT none) its matches registered all 8
# with the incremental mapper, 40-162° wrong, where the learned model alone is right on 0.57.
AGREE_DEG = 5.0
# LighterGlue runs on each photo's SHORTLIST best partners among the pairs to match, ranked by
# the front end's cheap `similarity`: a pair costs it 0.7 s at 2,048 points (bench/battery.py
# bands), so matching all 39 pairs of an unregistered photo at N = 10 took 7x SIFT's pipeline.
SHORTLIST = 4
# The photos and the pairs go to a pool of threads, one a core (at most MAX_WORKERS), each call
# on one torch thread (the front end's own setting). On the 2-core machine LighterGlue took
# 0.36 s a pair against 0.74 s one at a time and 0.41 s on two torch threads at idle; 0.70 /
# 1.09 / 2.67 s beside one other busy process, 1.04 / 1.49 / 2.07 s beside two (buddha, 2,048
# points); the matches bit for bit the same.
MAX_WORKERS = 8


def pairs_to_match(n: int, registered: Sequence[int], join: bool = True) -> list[tuple[int, int]]:
    """Photo pairs the matcher may run on: those with a photo SIFT left unregistered (join), or
    every pair (a database of the learned matches alone)."""
    done = set(registered)
    return [(a, b) for a in range(n) for b in range(a + 1, n)
            if not join or a not in done or b not in done]


def shortlist(pairs: Sequence[tuple[int, int]], score, choosers: set[int] | None = None,
              keep: int = SHORTLIST) -> list[tuple[int, int]]:
    """The pairs that a photo of `choosers` (None: every photo) keeps among its `keep` best
    partners by score(a, b), in the given order."""
    partners: dict[int, list[tuple[float, tuple[int, int]]]] = {}
    for pair in pairs:
        s = score(*pair)
        for k in pair:
            if choosers is None or k in choosers:
                partners.setdefault(k, []).append((s, pair))
    kept = {p for ranked in partners.values()
            for _, p in sorted(ranked, key=lambda x: -x[0])[:keep]}
    return [p for p in pairs if p in kept]


def _in_pool(fn: Callable, items: Sequence) -> list:
    """[fn(item) for item in items], the calls spread over a pool of threads (MAX_WORKERS)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    workers = max(1, min(len(items), cores or 1, MAX_WORKERS))
    if workers == 1:
        return [fn(item) for item in items]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(fn, items))


def _read(images: Path, name: str, masks: Path | None, size):
    """(grey uint8 at the front end's input size `size(w, h)`, (sx, sy) staged px per input
    px, the COLMAP mask at the staged size or None)."""
    with Image.open(images / name) as im:
        grey = im.convert("L")
    w, h = grey.size
    gw, gh = size(w, h)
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
                     seed: int, join: bool | None = None,
                     pairs: Sequence[tuple[int, int]] | None = None,
                     verify: bool = True) -> dict | None:
    """Write `target`: `source` (SIFT's database, a camera per image) with the front end's
    keypoints and verified matches (see the module); returns timings and counts, or None after
    one warning when the front end cannot run (`target` is then removed). join: None = JOIN;
    pairs: the photo pairs to match instead of `pairs_to_match`'s `shortlist` (a bench's
    sample, matched in full); verify=False: the matches unverified, their pairs listed in the
    pairs file beside `target` (`target.with_suffix(".pairs.txt")`) for the caller's own
    verification."""
    join = JOIN if join is None else join
    choosers = None  # the photos whose best partners LighterGlue matches (`shortlist`)
    if pairs is None:
        pairs = pairs_to_match(len(names), registered, join)
        choosers = set(range(len(names))) - set(registered) if join else set(range(len(names)))
    try:
        return _learned_database(pycolmap, conf_name, source, target, images, masks, names,
                                 pairs, seed, join, choosers, verify)
    except Exception as e:  # noqa: BLE001 - the front end may fail any way; SIFT's result stands
        logger.warning("the learned front end %s failed (%s: %s); keeping SIFT's reconstruction",
                       conf_name, type(e).__name__, e)
        target.unlink(missing_ok=True)
        return None


def _learned_database(pycolmap, conf_name, source, target, images, masks, names, pairs,
                      seed, join, choosers, verify=True) -> dict:
    from relpose_cli.inference import frontends

    start = time.perf_counter()
    frontend = frontends.load(conf_name)
    loaded = time.perf_counter()

    def extract(name: str):
        small, (sx, sy), keep = _read(images, name, masks, frontend.input_size)
        f = frontend.features(small)
        f.keypoints = f.keypoints * (sx, sy)  # COLMAP pixels of the staged image
        return f, set(_keypoints_in_mask(f.keypoints, keep).tolist())

    photos = _in_pool(extract, names)
    feats, kept = [f for f, _ in photos], [k for _, k in photos]
    extracted = time.perf_counter()
    if choosers is not None:
        pairs = shortlist(pairs, lambda a, b: frontend.similarity(feats[a], feats[b]), choosers)

    def match(pair: tuple[int, int]) -> np.ndarray:
        a, b = pair
        m = frontend.match(feats[a], feats[b])
        return m[[k for k, (i, j) in enumerate(m) if i in kept[a] and j in kept[b]]]

    matches = dict(zip(pairs, _in_pool(match, pairs), strict=True))
    matched = time.perf_counter()
    written = _write(pycolmap, source, target, names, feats, matches, join)
    pairs_file = target.with_suffix(".pairs.txt")
    pairs_file.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in written))
    if verify and written:
        pycolmap.verify_matches(target, pairs_file, pose_verification(pycolmap, seed))
    done = time.perf_counter()
    return {"frontend": conf_name, "pairs": len(pairs), "load_s": loaded - start,
            "extract_s": extracted - loaded, "match_s": matched - extracted,
            "verify_s": done - matched, "photos": len(names),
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


def pose_verification(pycolmap, seed: int):
    """COLMAP's two-view verification options, RANSAC seeded, with each pair's relative pose
    (`compute_relative_pose`, off by default): the rotations `two_view_rotations` reads."""
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = seed
    options.compute_relative_pose = True
    return options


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


def agrees(learned: dict[int, np.ndarray], sift: dict[int, np.ndarray],
           limit: float = AGREE_DEG) -> bool:
    """Whether `learned` (index -> R_cam_from_world) registers every image of `sift` with
    relative rotations within `limit` degrees of SIFT's."""
    if any(k not in learned for k in sift):
        return False
    keys = sorted(sift)
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            M = (learned[b] @ learned[a].T).T @ (sift[b] @ sift[a].T)
            if math.degrees(math.acos(float(np.clip((np.trace(M) - 1) / 2, -1, 1)))) > limit:
                return False
    return True


def remap(pycolmap, frontend: str, apart: Path, tmp: Path, images: Path, masks: Path | None,
          names: Sequence[str], groups: Sequence[int], index: dict[str, int], sift,
          scales, seed: int, results: dict) -> dict:
    """The front end's matches joined to SIFT's (`learned_database`), then
    `colmap_engine.LEARNED_MAPPERS` on them; the results that `agrees` with SIFT's chosen one
    (`sift`, a `Reconstruction`) are added to `results` as "<mapper>+<frontend>". Returns the
    step's counts and seconds (empty, after one warning, where the front end could not run)."""
    from relpose_cli.inference.colmap_engine import LEARNED_MAPPERS, _general_edges, _map
    from relpose_cli.inference.colmap_images import copy_matched, share_cameras

    start = time.perf_counter()
    apart2 = tmp / "learned.db"
    stats = learned_database(pycolmap, frontend, apart, apart2, images, masks, names,
                             sorted(sift.rotations), seed)
    if stats is None:
        return {}
    db2 = apart2
    if len(set(groups)) < len(groups):
        db2 = tmp / "learned-shared.db"
        share_cameras(pycolmap, apart2, db2, groups)
        copy_matched(pycolmap, apart2, db2)
    mapped = time.perf_counter()
    edges = _general_edges(pycolmap, db2, index)
    more = _map(pycolmap, db2, apart2, images, tmp / "sparse-learned", index, edges, scales,
                seed, LEARNED_MAPPERS)
    stats["counts"], stats["rejected"] = {}, []
    for label, (rec, model) in more.items():
        rec.mapper = f"{label}+{frontend}"  # cams.json's colmap_mapper says which matches
        stats["counts"][label] = len(rec.rotations)
        if agrees(rec.rotations, sift.rotations):
            results[rec.mapper] = (rec, model)
        else:
            stats["rejected"].append(label)
    stats.update(map_s=time.perf_counter() - mapped, total_s=time.perf_counter() - start)
    logger.info("learned front end %s: %s", frontend, stats)
    return stats
