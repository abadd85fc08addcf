"""pycolmap as the geometric engine: the photos' own reconstruction, where it registers them.

COLMAP's own pipeline is the floor: its features, matching and verification at their defaults
(SIFT on at most MAX_IMAGE_SIZE px, every pair), then both of its mappers on the one matched
database, the result registering more images kept (`choose`). Around it: one camera per image
size and EXIF phone model (SIMPLE_RADIAL, so COLMAP refines one focal length for the photos of
one capture, which share their lens; `colmap_images.camera_groups`), self-calibrated from the
view graph without EXIF (`focal_calibration`); the photos linked or, where COLMAP cannot read
them (HEIC, WebP, AVIF, CMYK, EXIF-rotated) or they are above 12 MP, handed over as converted
copies (`colmap_images.stage_images`); SIFT inside the masks or boxes the
caller passes (`folder.keypoint_region`: the object on a turntable, whose still background
would give the room's rotation; the whole photos otherwise). The kept reconstruction's cameras
are returned by image index, those the geometry pins down only weakly listed (`supported`);
images it leaves out, or every image when mapping fails, are simply absent; the model itself
(cameras, 2D points, coloured 3D points, in the photos' names and pixels) is kept as
`Reconstruction.sparse` for the exports' points (`sparse_model`, `export.points`). Nothing
here imports pycolmap until it is called, and a missing pycolmap or a failed reconstruction is
one warning line and an empty result, never an error.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from relpose_cli.data.images import photo_header
from relpose_cli.inference.colmap_images import (
    camera_groups,
    copy_matched,
    import_in_order,
    scale_focal,
    share_cameras,
    stage_images,
)
from relpose_cli.inference.sparse_model import sparse_from_pycolmap
from relpose_cli.log import logger

MAPPERS = ("incremental", "global")
# fewer registered images than this: the solve is the learned one (two registered photos are
# one verified relative rotation, and COLMAP's own pipeline keeps them)
MIN_REGISTERED = 2
# The reference pipeline's feature settings, pycolmap 4.2's defaults except SIFT on at most
# MAX_IMAGE_SIZE px on the long side (so with its upsampled first octave and 8192 features),
# every pair matched and verified with its default RANSAC: the cheaper settings tried before
# (reading small photos at 640 px, a 1600-px cap without upsampling above 1200 px, 2,500
# verification trials, a pair shortlist above ten photos) were each as good on average on
# gold_cape and renders but together lost registrations the reference makes on other captures
# (docs/experiments.md, "Hybrid v3").
MAX_IMAGE_SIZE = 1000
# A registered camera is well supported where the geometry pins it down: it observes at least
# MIN_POINTS of the model's 3D points, and either WELL_SEEN of them or one two-view edge to
# another registered image that is a general epipolar geometry (COLMAP's CALIBRATED /
# UNCALIBRATED) with at least MIN_EDGE_INLIERS inliers. Edges that a homography explains
# (PLANAR / PANORAMIC) do not count: on renders of boxes the global mapper registered views on
# such edges alone, with 35-66 points each and tens of degrees wrong, while small baselines are
# labelled so too and pin their cameras with hundreds of points (RESULTS.md). Every registered
# camera is kept (a filter dropping some lost cameras that COLMAP's own pipeline gets right); the
# others are listed as weak, the only ones the learned check may judge (`SolveOptions.check`).
MIN_POINTS = 8
WELL_SEEN = 100
MIN_EDGE_INLIERS = 30
# A mask pixel keeps features above half scale, as the floor's reference binarizes a set's masks
# (the boxes take soft masks above images.MASK_THRESHOLD, CO3D's 0.4: on CO3D's soft masks the
# extra rim lost the backpack's 3 photos that COLMAP registers with the half-scale masks)
FEATURE_MASK_THRESHOLD = 0.5
# The mappers run on the learned matches: the incremental one only. On four renders where SIFT
# left the fourth view (60° past the third) out, the global mapper registered it 75-82° wrong
# twice and the incremental one right (1.2-1.3°) twice and not at all twice (the issue's
# hloc-style run: the global mapper right on 13 % of an apple video's pairs).
LEARNED_MAPPERS = ("incremental",)
# Keep the largest model (cameras, 2D points, coloured 3D points) for the exports' points
KEEP_MODEL = True


@dataclass
class Reconstruction:
    """R_cam_from_world (3, 3) of each registered image index, and the refined shared focal in
    pixels of the displayed photos (None when nothing was registered, or the photos differ in
    size and so got one camera each)."""

    rotations: dict[int, np.ndarray] = field(default_factory=dict)
    focal: float | None = None
    mapper: str = "incremental"
    calibrated_focal: float | None = None  # the view graph's self-calibration, before mapping
    # the focal the calibration's check mapper refined on its own (`Calibration.bundle_adjusted`)
    bundle_adjusted_focal: float | None = None
    weak: list[int] = field(default_factory=list)  # registered, not well supported (`supported`)
    counts: dict[str, int] = field(default_factory=dict)  # images each mapper registered
    verified_edges: int = 0  # general two-view edges with >= focal_calibration.MIN_INLIERS
    # each registered image's focal in photo pixels (its camera's: one per size and EXIF model)
    focals: dict[int, float] = field(default_factory=dict)
    # the model itself (`sparse_model.SparseModel`: every registered image's camera, pose and
    # 2D points, the 3D points with colour and track), for points in the exports; None without
    sparse: object | None = None
    # the learned front end's run where SIFT left photos out (`learned_geometry`: its name,
    # pairs, seconds per step); empty where it did not run
    learned: dict = field(default_factory=dict)
    # {(i, j): two_view.TwoView} of the verified pairs with an unregistered photo
    two_view: dict = field(default_factory=dict)


def extraction_threads(n: int, cores: int | None = None) -> int:
    """SIFT threads for n photos on `cores` CPUs: the fewest at least `cores` whose last round
    still fills every core. COLMAP runs one photo a thread and by default as many threads as
    cores, so with 5 photos on 2 cores the fifth runs alone while a core idles; 3 threads
    share the cores (time-sliced) and end together: 2.5 photo-times against 3. Each photo's
    features are the same at any thread count (the images are numbered before extraction,
    `import_in_order`); at most 2 x cores + 1 threads, each holding one photo's scale space."""
    if cores is None:  # what COLMAP's -1 takes: the CPUs this process may run on
        cores = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                 else os.cpu_count() or 1)
    for threads in range(cores, min(n, 2 * cores + 1) + 1):
        if n % threads == 0 or n % threads >= cores:
            return threads
    return cores


def run_mapper(pycolmap, database: Path, images: Path, out: Path, mapper: str,
               seed: int) -> dict:
    """pycolmap's global or incremental mapper on a matched database -> its reconstructions."""
    # One thread: the mappers' threads make runs differ by degrees; mapping takes < 1 s of a
    # 20-photo reconstruction (docs/experiments.md), extraction and matching keep theirs.
    if mapper == "global":
        opts = pycolmap.GlobalPipelineOptions()
        opts.random_seed = seed
        opts.num_threads = 1
        return pycolmap.global_mapping(database, images, out, options=opts)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = seed
    opts.num_threads = 1
    return pycolmap.incremental_mapping(database, images, out, options=opts)


def _largest(maps: dict, index: dict[str, int], edges: Sequence[tuple[int, int, int]],
             mapper: str, scales: Sequence[tuple[float, float]] | None = None
             ) -> tuple[Reconstruction, object | None]:
    """The mapper's largest reconstruction as a `Reconstruction` (every registered camera, the
    ones `supported` does not pin down listed as weak, the shared camera's focal and each
    registered image's, in photo pixels: `scales` are photo pixels per staged pixel), and that
    pycolmap model (None when nothing registered)."""
    best, model = Reconstruction(mapper=mapper), None
    for rec in maps.values():
        posed = {index[im.name]: im for im in rec.images.values()
                 if im.has_pose and im.name in index}
        if len(posed) > len(best.rotations):
            keep = supported({k: im.num_points3D for k, im in posed.items()}, edges)
            focals = {k: scale_focal(float(im.camera.params[0]),
                                     scales[k] if scales is not None else (1.0, 1.0))
                      for k, im in posed.items()}
            shared = len(rec.cameras) == 1 and focals
            best = Reconstruction(
                {k: np.asarray(im.cam_from_world().rotation.matrix(), np.float64)
                 for k, im in posed.items()},
                next(iter(focals.values())) if shared else None, mapper,
                weak=sorted(set(posed) - set(keep)), focals=focals)
            model = rec
    return best, model


def _map(pycolmap, shared: Path, apart: Path, images: Path, out: Path, index: dict[str, int],
         edges: Sequence[tuple[int, int, int]], scales: Sequence[tuple[float, float]],
         seed: int, mappers: Sequence[str] = MAPPERS
         ) -> dict[str, tuple[Reconstruction, object | None]]:
    """{label: (`Reconstruction`, pycolmap model)} of the MAPPERS on the `shared` cameras'
    database and, where they leave photos out and the photos share cameras, again on `apart`,
    the same matches with COLMAP's own camera per image ("incremental/per-image"). Once one
    registers every photo the others are not run: they could only tie, and a tie keeps it."""
    results: dict[str, tuple[Reconstruction, object | None]] = {}

    def complete() -> bool:  # a result registering every photo: no other can register more
        return max((len(r.rotations) for r, _ in results.values()), default=0) == len(index)

    for database, suffix in ((shared, ""), (apart, "/per-image")):
        if suffix and (database == shared or complete()):
            break
        for mapper in mappers:
            if complete():
                break
            label = mapper + suffix
            (out / label).mkdir(parents=True)
            try:
                maps = run_mapper(pycolmap, database, images, out / label, mapper, seed)
            except Exception as e:  # noqa: BLE001 - the other mapper may still work
                logger.info("COLMAP's %s mapper failed (%s)", label, e)
                maps = {}
            results[label] = _largest(maps, index, edges, label, scales)
    return results


def choose(results: dict[str, tuple[Reconstruction, object | None]]
           ) -> tuple[Reconstruction, object | None]:
    """The mapper result to keep: the one registering more images; on a tie SIFT's matches
    before the learned ones ("+" in the label), the shared camera before a camera per image
    and the incremental mapper before the global one (on 50 frames of a figurine video both
    registered 49, the global one right on 0.54 of the pairs, the incremental one on all).
    `counts` records what each registered."""
    counts = {m: len(r.rotations) for m, (r, _) in results.items()}
    mapper = max(results, key=lambda m: (counts[m], "+" not in m, "/" not in m,
                                         m.startswith("incremental")))
    best, model = results[mapper]
    best.counts = counts
    return best, model


def supported(points: dict[int, int], edges: Sequence[tuple[int, int, int]]) -> list[int]:
    """The registered images whose camera the geometry pins down (see MIN_POINTS).

    points: 3D points observed by each registered image index; edges: (a, b, inliers) of the
    general (non-planar) verified two-view geometries between image indices."""
    general: dict[int, int] = {}
    for a, b, inliers in edges:
        if a in points and b in points and a != b:
            general[a] = max(general.get(a, 0), inliers)
            general[b] = max(general.get(b, 0), inliers)
    return sorted(k for k, n in points.items() if n >= MIN_POINTS and (
        n >= WELL_SEEN or general.get(k, 0) >= MIN_EDGE_INLIERS))


def _general_edges(pycolmap, database: Path, index: dict[str, int]) -> list[tuple[int, int, int]]:
    """(a, b, inliers) of the database's CALIBRATED / UNCALIBRATED two-view geometries."""
    general = {pycolmap.TwoViewGeometryConfiguration.CALIBRATED,
               pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED}
    db = pycolmap.Database.open(database)
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    edges = []
    for pair_id, geometry in zip(pair_ids, geometries, strict=True):
        if geometry.config in general:
            i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
            edges.append((index[names[i1]], index[names[i2]], len(geometry.inlier_matches)))
    return edges


def _box_mask(box, w: int, h: int) -> np.ndarray:
    mask = np.zeros((h, w), bool)
    x1, y1, x2, y2 = (int(round(float(v))) for v in box)
    mask[max(y1, 0):max(y2, 0), max(x1, 0):max(x2, 0)] = True
    return mask


def _write_masks(folder: Path, names: Sequence[str], sizes: Sequence[tuple[int, int]],
                 boxes: Sequence | None, masks: Sequence | None = None,
                 orientations: Sequence[int] | None = None,
                 out_sizes: Sequence[tuple[int, int]] | None = None) -> bool:
    """COLMAP mask files (white = keep features): the object mask as given (a mask shrunk by
    2 % of the long side lost registrations COLMAP makes with it), else the object box, else
    the whole image; False (no
    files) when there are neither. out_sizes: the (w, h) of the images COLMAP reads where they
    are copies smaller than the photos (`colmap_images.stage_images`)."""
    if (boxes is None or all(b is None for b in boxes)) and (
            masks is None or all(m is None for m in masks)):
        return False
    from relpose_cli.data.folder import displayed_mask
    from relpose_cli.errors import RelposeError

    for k, (name, (w, h)) in enumerate(zip(names, sizes, strict=True)):
        keep = None
        if masks is not None and masks[k] is not None:
            orient = orientations[k] if orientations is not None else 1
            try:
                keep = displayed_mask(masks[k], (w, h), orient, name) > FEATURE_MASK_THRESHOLD
            except RelposeError as e:
                logger.warning("image %d: unusable mask (%s); using its box", k, e)
            if keep is not None and not keep.any():
                logger.warning("image %d: empty mask; using its box", k)
                keep = None
        if keep is None:
            box = boxes[k] if boxes is not None else None
            keep = np.ones((h, w), bool) if box is None else _box_mask(box, w, h)
        mask = Image.fromarray(keep.astype(np.uint8) * 255)
        if out_sizes is not None and tuple(out_sizes[k]) != (w, h):
            mask = mask.resize(tuple(out_sizes[k]), Image.Resampling.NEAREST)
        target = folder / f"{name}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        mask.save(target)
    return True


def reconstruct(
    paths: Sequence[Path],
    sizes: Sequence[tuple[int, int]],
    boxes: Sequence | None = None,
    orientations: Sequence[int] | None = None,
    seed: int = 0,
    masks: Sequence | None = None,
    focal: float | None = None,
    models: Sequence[str] | None = None,
    beside: Callable[[], object] | None = None,
    frontend: str | None = None,
) -> Reconstruction:
    """Reconstruct the photos `paths` (displayed sizes `sizes`, optional object boxes in
    displayed pixels). Photos with an EXIF rotation are handed to COLMAP as displayed, so its
    cameras are those of the pictures a person sees.

    masks: optional per-photo object masks (PNG paths or (h, w) arrays, None for a photo
    without one) in displayed or stored pixels, or scaled (`folder.displayed_mask`). Features
    are then taken on the object only; photos without a usable mask keep their box (or the
    whole image). focal: a known focal in pixels (--focal, EXIF) the shared camera starts from;
    without it the focal is self-calibrated from the view graph (`focal_calibration`) before
    mapping, and the mapper refines it either way. models: each photo's EXIF "Make Model"
    (`PhotoSet.camera_models`): one camera per (size, model), `colmap_images.camera_groups`.
    Both MAPPERS run on the matched database (`choose` keeps one). frontend: a learned front
    end's conf (`frontends.CONFS`) run where SIFT's reconstruction registers at least
    MIN_REGISTERED photos but not all; its matches join SIFT's and the incremental mapper runs
    again (`learned_geometry.remap`); None: SIFT alone.

    beside: other work (the background test, `api._reconstruction`) run once on a second
    thread at the lowest CPU priority from when the matches are verified, while the one-thread
    mappers leave a core idle (beside extraction the boxes slowed COLMAP's SIFT threads); at
    the latest when the reconstruction fails or ends. Its exception is raised here."""
    if beside is None:
        return _pycolmap_reconstruct(paths, sizes, boxes, orientations, seed, masks, focal,
                                     models, lambda: None, frontend)
    with ThreadPoolExecutor(1) as pool:
        job: list[Future] = []

        def start() -> None:
            if not job:
                job.append(pool.submit(_idle_priority, beside))

        try:
            result = _pycolmap_reconstruct(paths, sizes, boxes, orientations, seed, masks,
                                           focal, models, start, frontend)
        finally:
            start()
        job[0].result()
    return result


def _idle_priority(fn: Callable[[], object]) -> object:
    """fn() on this thread at the lowest CPU priority (Linux sets it per thread), so it takes
    the core COLMAP leaves idle rather than slowing COLMAP's own threads down."""
    import threading

    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (AttributeError, OSError):  # not Linux: the usual priority
        pass
    return fn()


def _pycolmap_reconstruct(paths, sizes, boxes, orientations, seed, masks, focal, models,
                          matched: Callable[[], None], frontend: str | None = None
                          ) -> Reconstruction:
    try:
        import pycolmap
    except ImportError:
        logger.warning("pycolmap is not installed: solving from the learned energies only")
        return Reconstruction()
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3  # COLMAP logs every step: keep its lines off the terminal
    try:
        return _reconstruct(pycolmap, paths, sizes, boxes, orientations, seed, masks,
                            focal, models, matched, frontend)
    finally:
        pycolmap.logging.minloglevel = level


def _reconstruct(pycolmap, paths, sizes, boxes, orientations, seed: int,
                 masks=None, focal: float | None = None, models=None,
                 matched: Callable[[], None] = lambda: None,
                 frontend: str | None = None) -> Reconstruction:
    from relpose_cli.inference.focal_calibration import MIN_INLIERS, Calibration, calibrate

    pycolmap.set_random_seed(seed)  # RANSAC and the mappers draw from COLMAP's own generator
    groups = camera_groups(sizes, models)
    with tempfile.TemporaryDirectory(prefix="relpose-colmap-") as tmp:
        tmp_path = Path(tmp)
        images, mask_dir, out = tmp_path / "images", tmp_path / "masks", tmp_path / "sparse"
        for d in (images, mask_dir, out):
            d.mkdir()
        staged = stage_images(images, paths, sizes, orientations, groups, MAX_IMAGE_SIZE)
        names = staged.names
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_RADIAL"
        masked = _write_masks(mask_dir, names, sizes, boxes, masks, orientations,
                              out_sizes=staged.sizes)
        if masked:
            reader.mask_path = str(mask_dir)
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.max_image_size = MAX_IMAGE_SIZE
        extraction.num_threads = extraction_threads(len(names))
        shared = len(set(groups)) == 1  # one camera for the set
        if focal is not None and shared:
            w, h = staged.sizes[0]
            f = focal / ((staged.scales[0][0] + staged.scales[0][1]) / 2)
            reader.camera_params = f"{f},{w / 2},{h / 2},0"
        apart = tmp_path / "database.db"  # a camera per image: COLMAP's own
        db = apart
        calibration = Calibration()
        try:
            exif = any(photo_header(images / n).tags for n in names)
            import_in_order(pycolmap, apart, images, names, staged.sizes, reader, exif)
            if len(set(groups)) < len(groups):  # the photos' shared cameras, for mapping
                db = tmp_path / "shared.db"
                share_cameras(pycolmap, apart, db, groups)
            pycolmap.extract_features(apart, images, image_names=names,
                                      camera_mode=pycolmap.CameraMode.PER_IMAGE,
                                      reader_options=reader, extraction_options=extraction,
                                      device=pycolmap.Device.cpu)
            verification = pycolmap.TwoViewGeometryOptions()
            verification.ransac.random_seed = seed  # its default (-1): a new seed a run
            # matched and verified with a camera per image, as COLMAP's defaults do: with
            # one shared camera fewer pairs verified (5 of 10 against 9 on a 5-view walk)
            pycolmap.match_exhaustive(apart, verification_options=verification,
                                      device=pycolmap.Device.cpu)
            matched()
            if db != apart:
                copy_matched(pycolmap, apart, db)
            if focal is None and shared:
                calibration = calibrate(pycolmap, db, seed=seed)
            index = {n: k for k, n in enumerate(names)}
            edges = _general_edges(pycolmap, db, index)
            # the same count as focal_calibration.count_verified_edges, from the edges in hand
            verified = sum(inliers >= MIN_INLIERS for _, _, inliers in edges)
            results = _map(pycolmap, db, apart, images, out, index, edges, staged.scales, seed)
            best, model = choose(results)
            learned: dict = {}
            if frontend is not None and MIN_REGISTERED <= len(best.rotations) < len(names):
                from relpose_cli.inference.learned_geometry import remap

                learned = remap(pycolmap, frontend, apart, tmp_path, images,
                                mask_dir if masked else None, names, groups, index, best,
                                staged.scales, seed, results)
                best, model = choose(results)
            best.learned = learned
            if len(best.rotations) < len(names):
                from relpose_cli.inference.two_view import verified_rotations

                best.two_view = verified_rotations(pycolmap, db, tmp_path, names,
                                                   sorted(best.rotations), seed)
            if model is not None and KEEP_MODEL:
                try:
                    # the points keep the mapper's colours (COLMAP averages each point's
                    # pixels in the images it reads: the photos, or copies of at most 1000 px)
                    best.sparse = sparse_from_pycolmap(model, None, index, paths,
                                                       staged.scales)
                except Exception as e:  # noqa: BLE001 - the cameras stand without the model
                    logger.warning("cannot keep the reconstruction's points (%s)", e)
        except Exception as e:  # noqa: BLE001 - pycolmap raises plain RuntimeError / ValueError
            logger.warning("COLMAP reconstruction failed (%s): learned energies only", e)
            return Reconstruction()
    best.calibrated_focal = scale_focal(calibration.focal, staged.scales[0])
    best.bundle_adjusted_focal = scale_focal(calibration.bundle_adjusted, staged.scales[0])
    best.verified_edges = verified
    logger.info("COLMAP registered %s of %d images; kept the %s mapper's, %d of them weakly "
                "supported (focal %s, view graph %s)", best.counts, len(paths), best.mapper,
                len(best.weak), best.focal, calibration.focal)
    return best
