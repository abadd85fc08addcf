"""One shared focal length (pixels) self-calibrated from a matched COLMAP database.

For photos without EXIF, `pycolmap.extract_features` guesses f = 1.2 · max(w, h) and marks the
camera `has_prior_focal_length = False`; the two-view verification in `match_exhaustive` then
stores UNCALIBRATED geometries with a fundamental matrix F. `pycolmap.calibrate_view_graph`
(COLMAP's ViewGraphCalibrator, from GLOMAP) fits the focal lengths that bring every F closest to
an essential matrix, writes them into the database's cameras and upgrades the pairs to
CALIBRATED. It needs exactly that input: a camera with `has_prior_focal_length = True` is held
constant (the call still returns True), and its result lives in the database, not in any return
value.

Its solver starts from the camera's current focal and, on real object-centred captures, a cost
that is nearly flat along the focal (the cameras aim at one point, the classic degenerate case of
focal-from-F) leaves it close to wherever it started. So it is run from several starting focals
across the plausible fields of view, and a focal is accepted only when most starts agree on it
and the incremental mapper's bundle adjustment (the focal refined over multi-view tracks, from
the database's own guess, on a copy) builds a model and agrees. On 10 gold_cape photos (five
verified edges, a tree) the starts agreed on 12 % and 26 % too short and no model was built, so
that check is what turns them into None. Every failure, pycolmap error or disagreement gives
None, never an exception. Nothing imports pycolmap: the caller passes the module in.
"""

from __future__ import annotations

import math
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from relpose_cli.log import logger

START_FOVS_DEG = (80.0, 60.0, 45.0, 30.0, 20.0)  # starting fields of view for the calibrator
LOSS_SCALE = 0.1  # Cauchy scale on the F -> E residuals (COLMAP's default 0.01 moved less)
AGREE = 0.03  # starts agreeing within this relative focal distance
MAPPER_AGREE = 0.05  # the mapper's focal agreeing with theirs within this
MIN_INLIERS = 15  # a verified edge: a geometry with at least this many inlier matches


def _focal_for_fov(size: int, fov_deg: float) -> float:
    """Focal (pixels) giving the field of view `fov_deg` across `size` pixels."""
    return size / 2 / math.tan(math.radians(fov_deg) / 2)


def count_verified_edges(pycolmap: ModuleType, database_path: Path) -> int:
    """Image pairs whose two-view geometry is verified (CALIBRATED or UNCALIBRATED with at
    least MIN_INLIERS inlier matches): the edges the calibration can use."""
    usable = {pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
              pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED}
    db = pycolmap.Database.open(database_path)
    try:
        _, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    return sum(g.config in usable and len(g.inlier_matches) >= MIN_INLIERS for g in geometries)


def _shared_camera(pycolmap: ModuleType, database_path: Path):
    """The database's single camera, or None when it has none or several."""
    db = pycolmap.Database.open(database_path)
    try:
        cameras = db.read_all_cameras()
    finally:
        db.close()
    return cameras[0] if len(cameras) == 1 else None


def _set_focal(pycolmap: ModuleType, database_path: Path, focal: float) -> None:
    """Start the (only) camera at `focal`, free to move (no prior)."""
    db = pycolmap.Database.open(database_path)
    try:
        camera = db.read_all_cameras()[0]
        params = list(camera.params)
        for i in camera.focal_length_idxs():
            params[i] = focal
        camera.params = params
        camera.has_prior_focal_length = False
        db.update_camera(camera)
    finally:
        db.close()


def _calibrate_copy(pycolmap: ModuleType, source: Path, target: Path, start: float, seed: int,
                    write: bool) -> float | None:
    """calibrate_view_graph on a copy of `source` whose camera starts at `start` -> its focal
    (None when the call fails). `write` also re-estimates the pairs' poses at that focal, with
    the tolerances of match_exhaustive's verification (4 px, 15 inliers, no inlier ratio) and
    no pair dropped for its calibration error, so the mapper keeps every edge it would have had
    (measured: COLMAP's stricter defaults cost the global mapper 3–4 of 20 gold_cape photos)."""
    shutil.copyfile(source, target)
    _set_focal(pycolmap, target, start)
    options = pycolmap.ViewGraphCalibrationOptions()
    options.random_seed = seed
    options.loss_function_scale = LOSS_SCALE
    options.reestimate_relative_pose = write
    if write:
        options.max_calibration_error = 1e6
        options.relpose_max_error = 4.0
        options.relpose_min_num_inliers = MIN_INLIERS
        options.relpose_min_inlier_ratio = 0.0
    if not pycolmap.calibrate_view_graph(target, options):
        return None
    return float(_shared_camera(pycolmap, target).mean_focal_length())


def _consensus(focals: list[float], tol: float, out_of: int) -> float | None:
    """Median of the largest group of `focals` lying within `tol` of one of them, when it holds
    more than half of `out_of` tries; None otherwise."""
    best: list[float] = []
    for f in focals:
        group = sorted(g for g in focals if abs(g - f) <= tol * f)
        if len(group) > len(best):
            best = group
    if 2 * len(best) <= out_of:
        return None
    return best[len(best) // 2]


def _mapper_focal(pycolmap: ModuleType, database_path: Path, work: Path,
                  seed: int) -> float | None:
    """The focal the incremental mapper's bundle adjustment refines on a copy of the database
    (from its own guess), None when it builds no model of three or more images."""
    db = work / "mapper.db"
    shutil.copyfile(database_path, db)
    out = work / "mapper"
    out.mkdir()
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = seed
    options.num_threads = 1  # as colmap_engine.run_mapper: threaded bundle adjustment varies
    options.min_model_size = 3
    options.extract_colors = False
    options.multiple_models = False
    models = pycolmap.incremental_mapping(db, work, out, options=options)
    if not models:
        return None
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    if rec.num_reg_images() < 3:
        return None
    return float(next(iter(rec.cameras.values())).mean_focal_length())


@dataclass
class Calibration:
    """focal: the accepted self-calibrated focal (pixels) or None; bundle_adjusted: the focal the
    check's incremental mapper refined on its own (None when the check did not run or built no
    model of three or more images), kept whether it agreed or not."""

    focal: float | None = None
    bundle_adjusted: float | None = None


def calibrate_focal(pycolmap: ModuleType, database_path: Path | str, **options) -> float | None:
    """`calibrate(...).focal`: the self-calibrated shared focal (pixels) or None."""
    return calibrate(pycolmap, database_path, **options).focal


def calibrate(
    pycolmap: ModuleType,
    database_path: Path | str,
    *,
    min_edges: int = 3,
    fov_range_deg: tuple[float, float] = (10.0, 100.0),
    write_back: bool = True,
    check_with_mapper: bool = True,
    seed: int = 0,
) -> Calibration:
    """The self-calibrated shared focal (`Calibration.focal`, pixels) of a matched database
    (after `match_exhaustive`, before mapping); None with fewer than `min_edges` verified
    edges, not one shared camera, starts that disagree, a mapper check that contradicts it,
    a field of view outside `fov_range_deg`, or a pycolmap failure. With `write_back`, the
    database afterwards holds the calibrated camera and CALIBRATED pairs whose poses were
    re-estimated at that focal, so the mapper starts from it; on None the database is left
    untouched. The check mapper's own focal comes back too (`Calibration.bundle_adjusted`)."""
    database_path = Path(database_path)
    if not hasattr(pycolmap, "calibrate_view_graph"):
        logger.warning("this pycolmap has no calibrate_view_graph: focal not calibrated")
        return Calibration()
    log = getattr(pycolmap, "logging", None)
    level = getattr(log, "minloglevel", None)
    try:
        if level is not None:
            log.minloglevel = 3  # keep COLMAP's per-step log lines off the terminal
        return _calibrate(pycolmap, database_path, min_edges, fov_range_deg, write_back,
                          check_with_mapper, seed)
    except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError / ValueError
        logger.warning("focal self-calibration failed (%s)", e)
        return Calibration()
    finally:
        if level is not None:
            log.minloglevel = level


def _calibrate(pycolmap: ModuleType, database_path: Path, min_edges: int,
               fov_range_deg: tuple[float, float], write_back: bool, check_with_mapper: bool,
               seed: int) -> Calibration:
    camera = _shared_camera(pycolmap, database_path)
    if camera is None:
        logger.info("focal calibration: the database has no single shared camera")
        return Calibration()
    edges = count_verified_edges(pycolmap, database_path)
    if edges < min_edges:
        logger.info("focal calibration: %d verified edges (< %d)", edges, min_edges)
        return Calibration()
    size = max(camera.width, camera.height)
    f_lo, f_hi = (_focal_for_fov(size, fov) for fov in sorted(fov_range_deg, reverse=True))
    with tempfile.TemporaryDirectory(prefix="relpose-focal-") as tmp:
        work = Path(tmp)

        def from_start(k: int) -> float | None:
            start = _focal_for_fov(size, START_FOVS_DEG[k])
            f = _calibrate_copy(pycolmap, database_path, work / f"start{k}.db", start, seed,
                                write=False)
            # A focal left exactly at its start is one the calibrator rejected as degenerate.
            ok = f is not None and abs(f - start) > 1e-9 * start and f_lo <= f <= f_hi
            return f if ok else None

        # each start calibrates its own copy and COLMAP's call releases the GIL: two at a time
        with ThreadPoolExecutor(2) as pool:
            found = [f for f in pool.map(from_start, range(len(START_FOVS_DEG)))
                     if f is not None]
        focal = _consensus(found, AGREE, len(START_FOVS_DEG))
        logger.info("focal calibration: %d edges, starts -> %s px, consensus %s", edges,
                    [round(f) for f in found], None if focal is None else round(focal))
        if focal is None:
            return Calibration()
        mapped = None
        if check_with_mapper:
            mapped = _mapper_focal(pycolmap, database_path, work, seed)
            if mapped is None or abs(mapped - focal) > MAPPER_AGREE * focal:
                logger.info("focal calibration: the mapper's bundle adjustment gives %s px, "
                            "not %.0f px: rejected", mapped and round(mapped), focal)
                return Calibration(None, mapped)
        if write_back:
            final = work / "final.db"
            f = _calibrate_copy(pycolmap, database_path, final, focal, seed, write=True)
            if f is None or abs(f - focal) > AGREE * focal:
                return Calibration(None, mapped)
            shutil.copyfile(final, database_path)
            focal = f
    return Calibration(focal, mapped)
