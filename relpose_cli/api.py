"""The library behind the commands: `solve`, `pairwise` and `export`, each what its CLI calls.

    from relpose_cli import api
    solution = api.solve("photos/")                    # Solution: .cameras, .accuracy, ...
    print(solution.cameras.R)                          # (N, 3, 3) OpenCV R_cam_from_world
    api.export(solution.cameras, "colmap", "sparse/0")
    dist = api.pairwise("photos/a.jpg", "photos/b.jpg")  # P(R_2_from_1 | I1, I2)

`relpose solve` imports torch only where the photos' reconstruction leaves photos to the
learned model, so this module imports it only inside the functions that need it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.cameras import Cameras
from relpose_cli.inference.options import SolveOptions
from relpose_cli.log import logger
from relpose_cli.progress import progress as make_progress

EXPORTS = ("json", "colmap", "ply", "nerfstudio", "plot", "html")


@dataclass
class Solution:
    """What `solve` found. cameras: every photo's camera (cams.json's content); photos: the
    `PhotoSet` solved (names, paths, boxes and their sources, ground truth); focal_source:
    option | exif | colmap | default; accuracy: {15.0: Acc@15, 30.0: Acc@30} against the
    folder's cameras_gt.json, or None; reconstruction: pycolmap's, when geometry ran."""

    cameras: Cameras
    photos: Any
    focal_source: str
    accuracy: dict[float, float] | None = None
    reconstruction: Any = None
    fields: list[dict] | None = None  # per image: source, translation, camera (cams.json v2)


def solve(
    folder: str | Path,
    options: SolveOptions = SolveOptions(),
    weights: str | Path | None = None,
    focal: float | None = None,
    distance: float = 1.0,
    bboxes: str | Path | None = None,
    masks: str | Path | None = None,
    box: str = "auto",
    register: Cameras | str | Path | None = None,
    progress=None,
    find_boxes: bool = False,
) -> Solution:
    """Camera rotations (and object-facing cameras) of the photos in `folder`.

    options: the solve settings (`SolveOptions`: method, geometry, seed, ...). weights: a
    checkpoint (default the bundled model). focal: pixels (default EXIF, else COLMAP's
    self-calibration, else a 60° field of view). distance: t = (0, 0, distance). bboxes / masks
    / box: object boxes (a bboxes.json, a mask folder, else "auto" or "whole"). register:
    cameras (or a cams.json) kept fixed while the other photos are added. progress: a Rich
    Progress or None. Automatic boxes are found where the learned model needs its crops or
    the background may stand still; find_boxes: also where the geometry placed every photo of
    a walk around without them (`--save-boxes`; else cams.json says "whole", what was used).
    """
    from relpose_cli.data.autobox import check_mode
    from relpose_cli.data.folder import load_photo_set

    options.validate()
    if not (distance > 0 and np.isfinite(distance)):
        raise RelposeError(f"--distance must be a positive number, got {distance}")
    if focal is not None and not (focal > 0 and np.isfinite(focal)):
        raise RelposeError(f"--focal must be a positive number of pixels, got {focal}")
    if register is not None and options.geometry == "only":
        raise RelposeError("--geometry only cannot be combined with --register")
    box = check_mode(box)
    if isinstance(register, str | Path):
        from relpose_cli.export.json_io import read_cameras

        register = read_cameras(register)
    if weights is not None and options.geometry != "only":
        check_checkpoint_file(Path(weights))  # before the geometry starts
    # automatic boxes for a geometry solve are found when needed (`_solve`)
    geometry = register is None and options.geometry != "off"
    photo_set = load_photo_set(folder, bboxes=bboxes, masks=masks,
                               box="whole" if geometry else box)
    auto = geometry and box == "auto" and photo_set.boxes is None
    if progress is None:
        with make_progress(quiet=True) as bar:
            return _solve(photo_set, options, weights, focal, distance, register, bar, auto,
                          find_boxes)
    return _solve(photo_set, options, weights, focal, distance, register, progress, auto,
                  find_boxes)


def _solve(photo_set, opts: SolveOptions, weights, focal, distance, old, bar,
           auto: bool = False, find_boxes: bool = False) -> Solution:
    from relpose_cli.data.folder import add_auto_boxes

    prior, focal_source = known_focal(photo_set, focal)
    recon = None
    if old is None and opts.geometry != "off":
        recon, found = _reconstruction(photo_set, prior, opts.seed, bar, auto,
                                       opts.geometry_frontend())
        auto = auto and not found
    complete = recon is not None and all(k in recon.rotations for k in range(len(photo_set)))
    alone = recon is not None and (opts.geometry == "only" or complete)
    if auto and (find_boxes or not alone):
        add_auto_boxes(photo_set)  # the learned model's crops (or --save-boxes)
    if alone:
        # the geometry placed every photo (or was asked for alone): no model, no torch
        from relpose_cli.inference.geometry_only import colmap_only_rotations

        model, res = None, colmap_only_rotations(recon, len(photo_set), opts.geometry)
    else:
        model, res = _learned(photo_set, opts, weights, recon, old, bar)
    focal_px, focal_source = final_focal(photo_set, recon, prior, focal_source)
    res.settings["focal_source"] = focal_source
    meta = {"model": None, "solver": res.settings}
    if model is not None:
        from relpose_cli.model.weights import model_id

        meta["model"] = model_id(model)
    cams = Cameras.object_facing(
        photo_set.names, res.rotations, [w for w, _ in photo_set.sizes],
        [h for _, h in photo_set.sizes], distance=distance, focal=focal_px,
        confidence=res.confidence, meta=meta,
    )
    if old is not None:  # old cameras keep everything they had, not only their rotations
        pos = {n: k for k, n in enumerate(old.names)}
        for k, n in enumerate(cams.names):
            if n in pos:
                j = pos[n]
                cams.R[k], cams.t[k], cams.focal[k] = old.R[j], old.t[j], old.focal[j]
                cams.confidence[k] = old.confidence[j]
    from relpose_cli.export.points import geometry_cameras, reconstructed_indices
    from relpose_cli.inference.colmap_images import camera_groups

    from_rec = reconstructed_indices(res.settings, recon, len(photo_set)) if old is None else []
    cams, fields = geometry_cameras(cams, recon.sparse if recon is not None else None, from_rec,
                                    distance, camera_groups(photo_set.sizes,
                                                            photo_set.camera_models))
    if model is not None and recon is not None and recon.two_view:
        from relpose_cli.inference.two_view import sources

        kinds = sources(cams.R, [f["source"] for f in fields], recon.two_view)
        for f, kind in zip(fields, kinds, strict=True):
            f["source"] = kind
    return Solution(cams, photo_set, focal_source, gt_accuracy(photo_set, cams.R), recon,
                    fields)


def _learned(photo_set, opts: SolveOptions, weights, recon, old, bar):
    """(model, SolveResult) of the learned energies: placing the photos the reconstruction
    `recon` left out, the whole solve (no reconstruction), or adding photos to the `old`
    cameras kept fixed."""
    import torch

    from relpose_cli.data.folder import load_crops
    from relpose_cli.data.images import to_tensor
    from relpose_cli.inference.pipeline import (
        colmap_hybrid_rotations,
        estimate_rotations,
        register_rotations,
    )
    from relpose_cli.model.weights import load_model

    model = load_model(weights)
    images = to_tensor([c.image for c in load_crops(photo_set, model.image_size)])
    if recon is not None:
        return model, colmap_hybrid_rotations(model, images, recon, opts, progress=bar)
    if old is None:
        return model, estimate_rotations(model, images, opts, progress=bar)
    index = {n: k for k, n in enumerate(photo_set.names)}
    missing = [n for n in old.names if n not in index]
    if missing:
        raise RelposeError(f"the cameras to keep include {missing[0]}, which is not in "
                           f"{photo_set.root}")
    fixed = {index[n]: torch.as_tensor(old.R[k]) for k, n in enumerate(old.names)}
    res = register_rotations(model, images, fixed, opts, progress=bar)
    res.settings["geometry"] = "off"  # registration uses the learned energies only
    return model, res


@dataclass
class PairResult:
    """What `pairwise` found: distribution (a `PairDistribution` over the rotations tried:
    rotations, energies, probs, entropy; modes by `inference.distribution.find_modes`), the two
    network crops (S, S, 3) uint8, and for given query rotations their energy and log density
    relative to the uniform measure (else None)."""

    distribution: Any
    crops: tuple[np.ndarray, np.ndarray]
    query: list[dict[str, float]] | None = None


def pairwise(
    image1: str | Path,
    image2: str | Path,
    weights: str | Path | None = None,
    box1: tuple[float, float, float, float] | None = None,
    box2: tuple[float, float, float, float] | None = None,
    box: str = "auto",
    samples: int = 50000,
    grid: int | None = None,
    seed: int = 0,
    rotations=None,
) -> PairResult:
    """P(R_2_from_1 | I1, I2) of two photos over `samples` uniform rotations (or the HEALPix
    grid of level `grid`). box1 / box2: object boxes in pixels, else `box` (auto: estimated;
    whole: the whole image). rotations: (Q, 3, 3) R_2_from_1 to score as well."""
    import math

    import torch

    from relpose_cli.data.autobox import auto_boxes, check_mode
    from relpose_cli.data.images import make_crop, read_image, to_tensor
    from relpose_cli.geometry.so3_grid import healpix_grid, uniform_samples
    from relpose_cli.inference.distribution import pair_distribution
    from relpose_cli.model.weights import load_model

    paths = [Path(image1), Path(image2)]
    for p in paths:
        if not p.is_file():
            raise RelposeError(f"image not found: {p}")
    if paths[0].resolve() == paths[1].resolve():
        raise RelposeError(f"the same image was given twice: {paths[0]}")
    if samples < 1:
        raise RelposeError("--samples must be positive")
    boxes = [box1, box2]
    if check_mode(box) == "auto" and None in boxes:
        auto, _ = auto_boxes(paths)
        boxes = [b if b is not None else a for b, a in zip(boxes, auto, strict=True)]
    model = load_model(weights)
    crops = tuple(make_crop(read_image(p), b, model.image_size, name=p.name)[0]
                  for p, b in zip(paths, boxes, strict=True))
    with torch.no_grad():
        feats = model.encode(to_tensor(list(crops)))
    rots = (healpix_grid(grid) if grid is not None
            else uniform_samples(samples, torch.Generator().manual_seed(seed)))
    dist = pair_distribution(model, feats[0], feats[1], rots)
    query = None
    if rotations is not None:
        with torch.no_grad():
            pair = model.pair_embedding(feats[:1], feats[1:])
            e_q = model.score(pair, model.query_embedding(torch.as_tensor(rotations).float()))[0]
        # log-probability density relative to the uniform measure, estimated with the samples
        log_z = torch.logsumexp(dist.energies, 0) - math.log(len(rots))
        query = [{"energy": float(e), "log_prob": float(e - log_z)} for e in e_q]
    return PairResult(dist, crops, query)


def export(
    cameras: Cameras,
    to: str,
    out: str | Path,
    scale: float | None = None,
    images_root: str | Path | None = None,
    shared_camera: bool = False,
    binary: bool = False,
    source: str | Path | None = None,
    points: bool = True,
    gt: str | Path | None = None,
    thumb: int = 256,
) -> Path:
    """Write `cameras` for another tool -> the path written.

    to: json (cams.json) | colmap (a model folder: text, or `binary`; `shared_camera`: one
    camera for all images) | ply (camera frusta) | nerfstudio (transforms.json, file paths
    relative to `images_root`) | plot (PNG; thumbnails from `images_root`) | html (the viewer:
    each photo on its frustum, `thumb` px on its long side, from `images_root`, else beside
    `source`, the cams.json whose boxes, sources and points it shows; the ground truth from
    `gt`, else the set folder's cameras_gt.json). scale: frustum size (default from the camera
    spread).
    colmap with a cams.json `source`: one camera per camera group of its images and, when
    `points` and `relpose solve` kept the geometry's model beside it (`<stem>.sparse/`), the 2D
    points and points3D triangulated with the cameras (`export.points.colmap_extras`).
    """
    out = Path(out)
    root = Path(images_root) if images_root is not None else None
    if to == "json":
        from relpose_cli.export.json_io import write_cameras

        return write_cameras(cameras, out)
    if to == "colmap":
        from relpose_cli.export.colmap import write_colmap
        from relpose_cli.export.points import colmap_extras

        groups, pts = colmap_extras(cameras, Path(source) if source else None, points)
        return write_colmap(cameras, out, shared_camera=shared_camera, binary=binary,
                            groups=groups, points=pts)
    if to == "ply":
        from relpose_cli.export.ply import write_ply

        return write_ply(cameras, out, scale=scale)
    if to == "nerfstudio":
        from relpose_cli.export.nerfstudio import write_transforms

        return write_transforms(cameras, out, images_root=root)
    if to == "plot":
        from relpose_cli.export.plots import load_thumbnails, write_plot

        thumbs = load_thumbnails(cameras, root) if root is not None else None
        return write_plot(cameras, out, scale=scale, thumbnails=thumbs)
    if to == "html":
        return _write_html(cameras, out, scale, root, Path(source) if source else None,
                           Path(gt) if gt is not None else None, thumb, points)
    raise RelposeError(f"unknown export {to!r}; choose one of {', '.join(EXPORTS)}")


def _write_html(cams: Cameras, out: Path, scale: float | None, images_root: Path | None,
                source: Path | None, gt: Path | None, thumb: int, points: bool) -> Path:
    """The viewer page with the photos on their frusta, the points, and the ground truth."""
    from relpose_cli.export.html import check_thumb, page_inputs, write_html

    if images_root is not None and not images_root.is_dir():
        raise RelposeError(f"--images-root {images_root} is not a folder")
    if gt is not None and not gt.is_file():
        raise RelposeError(f"ground-truth file not found: {gt}")
    inputs = page_inputs(cams, source, images_root, gt=gt, thumb=check_thumb(thumb),
                         points=points)
    named = images_root if images_root is not None else source
    if named is not None and named.name == "images":
        named = named.parent
    title = f"relpose: {named.name}" if named is not None else "relpose cameras"
    return write_html(cams, out, scale=scale, title=title, inputs=inputs)


# --------------------------------------------------------------------------------------------
# solve's steps


def check_checkpoint_file(path: Path) -> None:
    """Fail now, without torch, on a checkpoint that is missing or that no PyTorch file can be:
    torch.save writes a zip archive, older PyTorch a pickle (first byte 0x80)."""
    if not path.is_file():
        raise RelposeError(f"checkpoint not found: {path}")
    with open(path, "rb") as f:
        head = f.read(4)
    if not (head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"):
        raise RelposeError(f"cannot read checkpoint {path}: not a valid PyTorch file "
                           "(neither a zip archive nor a pickle)")


def known_focal(photo_set, focal: float | None) -> tuple[np.ndarray | None, str]:
    """Per-photo focal (pixels) known before any geometry, and its source: --focal ("option"),
    else EXIF 35 mm equivalents when every photo has one ("exif"), else (None, "default")."""
    from relpose_cli.data.images import exif_focal

    n = len(photo_set)
    if focal is not None:
        return np.full(n, float(focal)), "option"
    exif = [exif_focal(p, w, h) for p, (w, h) in zip(photo_set.paths, photo_set.sizes,
                                                     strict=True)]
    if all(f is not None for f in exif):
        return np.asarray(exif, dtype=np.float64), "exif"
    return None, "default"


MIN_FOCAL_IMAGES = 3  # a mapper's focal refined over fewer registered photos is not trusted


def final_focal(photo_set, recon, prior: np.ndarray | None, source: str
                ) -> tuple[np.ndarray | None, str]:
    """The focal to write: a known one (--focal, EXIF), else COLMAP's shared focal when it is
    plausible (refined by the mapper when it registered enough images, else the view graph's
    self-calibration, else the bundle adjustment of the calibration's check mapper, which
    builds a model where the main mapper may not), else None (the default field of view)."""
    if prior is not None or recon is None:
        return prior, source
    longest = max(max(size) for size in photo_set.sizes)

    def plausible(f: float | None) -> bool:  # fields of view between ~10° and ~100°
        return f is not None and 0.4 * longest <= f <= 6 * longest

    if len(recon.rotations) >= MIN_FOCAL_IMAGES and plausible(recon.focal):
        return np.full(len(photo_set), float(recon.focal)), "colmap"
    for f in (recon.calibrated_focal, recon.bundle_adjusted_focal):
        if plausible(f):
            return np.full(len(photo_set), float(f)), "colmap"
    return None, "default"


def gt_accuracy(photo_set, R: np.ndarray) -> dict[float, float] | None:
    """Acc@15/30 over all ordered pairs of the images that have ground truth (≥ 2), else None
    (numpy, so a solve the geometry placed alone never imports torch)."""
    if not photo_set.gt:
        return None
    keep = [k for k, n in enumerate(photo_set.names) if n in photo_set.gt]
    if len(keep) < 2:
        return None
    from relpose_cli.geometry.rotations_np import relative_errors_deg

    R_gt = np.stack([photo_set.gt[photo_set.names[k]].R for k in keep])
    errors = relative_errors_deg(np.asarray(R, np.float64)[keep], R_gt)
    return {t: float(np.mean(errors < t)) for t in (15.0, 30.0)}  # strictly, as metrics.accuracy


def _reconstruction(photo_set, prior: np.ndarray | None, seed: int, bar, auto: bool,
                    frontend: str | None = None):
    """(pycolmap's reconstruction of the photos, whether the automatic boxes were found).

    Keypoints on the whole photos, on the object only when the background stands still
    (`folder.keypoint_region`); the shared camera started at a known focal. auto: the set has
    no boxes yet: beside the mapping of the whole photos (a walk around, the usual capture)
    their border strips tell whether the background may stand still (`may_stand_still`); only
    then are the boxes found, and the reconstruction runs again on the objects where they show
    a still background. Where the photos' masks leave the whole-photo mapping short of some
    photos, it runs again inside the masks (COLMAP's pipeline with the set's masks, the
    reference the battery holds it to) and the one registering more is kept. frontend: the
    learned front end run where a reconstruction leaves photos out (`SolveOptions.frontend`)."""
    from relpose_cli.data.background import may_stand_still
    from relpose_cli.data.folder import add_auto_boxes, keypoint_region
    from relpose_cli.inference.colmap_engine import reconstruct

    task = bar.add_task("COLMAP reconstruction", total=None)
    start = None  # one shared camera takes one focal: a known one when the photos agree on it
    if prior is not None and np.ptp(prior) <= 0.01 * np.median(prior):
        start = float(np.median(prior))

    def run(boxes=None, masks=None, beside=None):
        return reconstruct(photo_set.paths, photo_set.sizes, boxes, photo_set.orientations,
                           seed=seed, masks=masks, focal=start, models=photo_set.camera_models,
                           beside=beside, frontend=frontend)

    found = []

    def boxes_if_still() -> None:
        if may_stand_still(photo_set.paths):
            found.append(add_auto_boxes(photo_set))

    if auto:
        recon = run(beside=boxes_if_still)
        if found:
            boxes, masks = keypoint_region(photo_set)
            if boxes is not None:
                recon = run(boxes, masks)
    else:
        boxes, masks = keypoint_region(photo_set)
        recon = run(boxes, masks)
        masked = any(m is not None for m in photo_set.mask_paths)
        if boxes is None and masked and len(recon.rotations) < len(photo_set):
            inside = run(*keypoint_region(photo_set, still=True))
            if len(inside.rotations) > len(recon.rotations):
                logger.info("features inside the masks register %d photos, the whole photos "
                            "%d: keeping the masks'", len(inside.rotations),
                            len(recon.rotations))
                recon = inside
    bar.update(task, total=1, completed=1)
    return recon, bool(found)
