"""`relpose solve DIR --out cams.json`: camera rotations for a folder of photos of one object."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import numpy as np
import torch
import typer
from rich.table import Table

from relpose_cli.cli.common import console, handle_errors, progress
from relpose_cli.errors import RelposeError
from relpose_cli.inference.solvers import METHODS

GEOMETRY_CROP = 32  # crop size under --geometry only (no network looks at the crops)


def _check_parent(path: Path | None, what: str) -> None:
    """Fail before the long computation when an output cannot be written."""
    if path is None:
        return
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise RelposeError(f"cannot write {what} {path}: folder {parent} does not exist")
    if path.is_dir() and what != "COLMAP folder":
        raise RelposeError(f"cannot write {what} {path}: it is a folder")


def _validate(method: str, iterations: int | None, samples: int | None, distance: float,
              focal: float | None, grid_level: int, coarse_level: int | None,
              geometry: str = "off", geometry_weight: float = 1.0) -> None:
    from relpose_cli.inference.geometry import check_mode

    if geometry != "colmap":
        check_mode(geometry)
    if not (geometry_weight >= 0 and math.isfinite(geometry_weight)):
        raise RelposeError(f"--geometry-weight must be non-negative, got {geometry_weight}")
    if method not in METHODS:
        raise RelposeError(f"unknown --method {method!r}; choose one of {', '.join(METHODS)}")
    if iterations is not None and iterations < 1:
        raise RelposeError(f"--iterations must be at least 1, got {iterations}")
    if samples is not None and samples < 0:
        raise RelposeError(f"--samples must be non-negative, got {samples}")
    if not (distance > 0 and math.isfinite(distance)):
        raise RelposeError(f"--distance must be a positive number, got {distance}")
    if focal is not None and not (focal > 0 and math.isfinite(focal)):
        raise RelposeError(f"--focal must be a positive number of pixels, got {focal}")
    if not 1 <= grid_level <= 4:
        raise RelposeError(f"--grid-level must be 1..4, got {grid_level}")
    if coarse_level is not None and not 0 <= coarse_level <= grid_level:
        raise RelposeError(f"--coarse-level must be 0..{grid_level}, got {coarse_level}")


def _exif_focal(path: Path, width: int, height: int) -> float | None:
    """Focal length in pixels from the photo's EXIF 35 mm equivalent, else None."""
    from PIL import Image

    from relpose_cli.inference.geometry import focal_from_exif

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            tags = dict(exif)
            tags.update(exif.get_ifd(0x8769))  # the Exif IFD holds FocalLengthIn35mmFilm
    except Exception:  # unreadable or malformed EXIF: fall back to the default field of view
        return None
    return focal_from_exif(tags, width, height)


def _intrinsics(photo_set, crops, focal: float | None) -> tuple[list[np.ndarray], list[str]]:
    """Per-image K (3, 3) for the two-view geometry, and where each focal came from.

    --focal if given, else the EXIF 35 mm-equivalent focal, else the default field of view
    (relpose_cli.geometry.cameras.DEFAULT_FOV_DEG across the long side); principal point at the
    image centre. Sizes are those of the displayed (EXIF-rotated) photos.
    """
    from relpose_cli.inference.geometry import default_intrinsics

    Ks, sources = [], []
    for path, crop in zip(photo_set.paths, crops, strict=True):
        f, source = focal, "option"
        if f is None:
            f, source = _exif_focal(path, crop.width, crop.height), "exif"
        if f is None:
            source = "default"
        Ks.append(default_intrinsics(crop.width, crop.height, f))
        sources.append(source)
    return Ks, sources


def _geometry_factors(photo_set, crops, focal: float | None, bar) -> tuple[dict, dict]:
    """Two-view factors from the full photos, the square crop boxes and per-image Ks.

    Returns the factors and a summary for the solver settings (focal sources).
    """
    from relpose_cli.data.images import read_image
    from relpose_cli.inference.pipeline import estimate_geometry_factors

    Ks, sources = _intrinsics(photo_set, crops, focal)
    full = [read_image(p) for p in photo_set.paths]
    factors = estimate_geometry_factors(full, [c.box for c in crops], Ks, progress=bar)
    return factors, {s: sources.count(s) for s in sorted(set(sources))}


def _colmap_hybrid(photo_set, crops, model, images, seed: int, focal: float | None, bar):
    """`--geometry colmap`: pycolmap on the photos (features inside the crop boxes), its
    cameras kept, the rest placed by the learned energies. Returns the result and the focal to
    write: --focal, else COLMAP's refined shared focal when it registered enough images."""
    from relpose_cli.data.folder import keypoint_boxes
    from relpose_cli.inference.colmap_engine import reconstruct
    from relpose_cli.inference.pipeline import MIN_REGISTERED, colmap_hybrid_rotations

    task = bar.add_task("COLMAP reconstruction", total=None)
    recon = reconstruct(photo_set.paths, photo_set.sizes, keypoint_boxes(photo_set, crops),
                        photo_set.orientations, seed=seed)
    bar.update(task, total=1, completed=1)
    res = colmap_hybrid_rotations(model, images, recon, seed=seed, progress=bar)
    source = "option" if focal is not None else "default"
    longest = max(max(size) for size in photo_set.sizes)
    # a 3-view model can converge on any focal: keep fields of view between ~10° and ~100°
    plausible = recon.focal is not None and 0.4 * longest <= recon.focal <= 6 * longest
    if focal is None and len(recon.rotations) >= MIN_REGISTERED and plausible:
        focal, source = recon.focal, "colmap"
    res.settings["focal_source"] = source
    return res, focal


def _gt_accuracy(photo_set, R: np.ndarray) -> dict[float, float] | None:
    """Acc@15/30 over all ordered pairs of the images that have ground truth (≥ 2), else None."""
    from relpose_cli.inference.pipeline import pairwise_accuracy

    if not photo_set.gt:
        return None
    keep = [k for k, n in enumerate(photo_set.names) if n in photo_set.gt]
    if len(keep) < 2:
        return None
    R_gt = np.stack([photo_set.gt[photo_set.names[k]].R for k in keep])
    return pairwise_accuracy(R[keep], R_gt)


def _report(cams, acc: dict[float, float] | None) -> None:
    from relpose_cli.geometry.rotations import euler_yaw_pitch_roll

    ypr = np.degrees(euler_yaw_pitch_roll(torch.as_tensor(cams.R)).numpy())
    table = Table(title="Recovered rotations (degrees, OpenCV R_cam_from_world; camera 0 = I)")
    for col in ("camera", "image", "yaw", "pitch", "roll", "confidence"):
        table.add_column(col, justify="left" if col == "image" else "right")
    for k, name in enumerate(cams.names):
        y, p, r = ypr[k]
        table.add_row(str(k), name, f"{y:.1f}", f"{p:.1f}", f"{r:.1f}",
                      f"{cams.confidence[k]:.2f}")
    console.print(table)
    if acc is not None:
        console.print(
            f"ground truth: Acc@15 {100 * acc[15.0]:.1f}%  Acc@30 {100 * acc[30.0]:.1f}% "
            "(all ordered pairs)"
        )


@handle_errors
def command(
    folder: Annotated[Path, typer.Argument(help="Photo folder (images directly or in images/).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output cams.json (required).")],
    method: Annotated[
        str, typer.Option(help="sequential | mst | coordinate-ascent | gradient-ascent.")
    ] = "coordinate-ascent",
    faithful: Annotated[
        bool, typer.Option("--faithful", help="Paper settings: 200 steps × 250,000 samples.")
    ] = False,
    seed: Annotated[int, typer.Option(help="Random seed of the solver.")] = 0,
    weights: Annotated[
        Path | None, typer.Option(help="Model checkpoint (default: the bundled model).")
    ] = None,
    iterations: Annotated[
        int | None,
        typer.Option(help="Coordinate-ascent steps (faithful) / max sweeps (fast) / Adam steps."),
    ] = None,
    samples: Annotated[
        int | None, typer.Option(help="Uniform candidate rotations per coordinate-ascent step.")
    ] = None,
    distance: Annotated[
        float, typer.Option(help="Camera distance to the object: t = (0, 0, d).")
    ] = 1.0,
    focal: Annotated[
        float | None, typer.Option(help="Focal length in pixels (default: a standard FOV).")
    ] = None,
    bboxes: Annotated[Path | None, typer.Option(help="bboxes.json with object boxes.")] = None,
    masks: Annotated[Path | None, typer.Option(help="Folder of <stem>.png object masks.")] = None,
    box: Annotated[
        str, typer.Option("--box", help="Without boxes or masks: auto = estimate one object box "
                          "per photo (whole image where implausible); whole = the whole image.")
    ] = "auto",
    save_boxes: Annotated[
        Path | None,
        typer.Option("--save-boxes", help="Also write the boxes used as a bboxes.json mapping "
                     "(to inspect, correct and pass back with --bboxes)."),
    ] = None,
    colmap: Annotated[
        Path | None, typer.Option(help="Also write a COLMAP text model into this folder.")
    ] = None,
    ply: Annotated[Path | None, typer.Option(help="Also write camera frusta as PLY.")] = None,
    register: Annotated[
        Path | None,
        typer.Option(help="Existing cams.json: keep its cameras fixed and add the new images."),
    ] = None,
    grid_level: Annotated[
        int, typer.Option(help="HEALPix level of the pairwise table (3 = 36,864 rotations).")
    ] = 3,
    coarse_level: Annotated[
        int | None,
        typer.Option(help="Full table only at this level, refined to --grid-level around the "
                     "best cells (default 1; faithful: full grid)."),
    ] = None,
    geometry: Annotated[
        str,
        typer.Option(help="Two-view SIFT geometry: auto = added to the learned energies where a "
                     "pair has a trustworthy estimate, then refined; off = learned only; "
                     "only = geometry alone (no model); colmap = pycolmap's reconstruction of "
                     "the photos, its cameras kept, the learned energies placing the rest "
                     "(experimental)."),
    ] = "auto",
    geometry_weight: Annotated[
        float, typer.Option(help="Weight λ of the geometric factors (--geometry auto / only).")
    ] = 1.0,  # = geometry.DEFAULT_WEIGHT (a literal: importing it at startup pulls cv2; tested)
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress or table.")] = False,
) -> None:
    """Recover camera rotations of the photos in DIR and write cams.json (+ COLMAP / PLY)."""
    from relpose_cli.data.autobox import check_mode
    from relpose_cli.data.folder import image_boxes, load_crops, load_photo_set, write_bboxes
    from relpose_cli.data.images import to_tensor
    from relpose_cli.export.json_io import read_cameras, write_cameras
    from relpose_cli.geometry.cameras import Cameras
    from relpose_cli.inference.pipeline import estimate_rotations, register_rotations
    from relpose_cli.model.weights import load_model, model_id

    _validate(method, iterations, samples, distance, focal, grid_level, coarse_level, geometry,
              geometry_weight)
    if register is not None and geometry in ("only", "colmap"):
        raise RelposeError(f"--geometry {geometry} cannot be combined with --register")
    box = check_mode(box)
    _check_parent(out, "output")
    _check_parent(save_boxes, "box file")
    _check_parent(ply, "PLY file")
    _check_parent(colmap, "COLMAP folder")
    if colmap is not None and colmap.exists() and not colmap.is_dir():
        raise RelposeError(f"--colmap {colmap} exists and is not a folder")
    old = read_cameras(register) if register is not None else None
    photo_set = load_photo_set(folder, bboxes=bboxes, masks=masks, box=box)
    # --geometry only needs no network: the crops only give the boxes (and N) then
    model = load_model(weights) if geometry != "only" else None
    crops = load_crops(photo_set, model.image_size if model is not None else GEOMETRY_CROP)
    images = to_tensor([c.image for c in crops])
    widths = [c.width for c in crops]
    heights = [c.height for c in crops]
    table_opts = {"level": grid_level}
    if coarse_level is not None:
        table_opts["coarse_level"] = None if coarse_level == grid_level else coarse_level

    with progress(quiet) as bar:
        if old is None and geometry == "colmap":
            res, focal = _colmap_hybrid(photo_set, crops, model, images, seed, focal, bar)
        elif old is None:
            factors, focal_sources = {}, {}
            if geometry != "off":
                factors, focal_sources = _geometry_factors(photo_set, crops, focal, bar)
            res = estimate_rotations(
                model, images, method=method, seed=seed, iterations=iterations, samples=samples,
                faithful=faithful, progress=bar, factors=factors, geometry=geometry,
                geometry_weight=geometry_weight, **table_opts,
            )
            if geometry != "off":
                res.settings["geometry_focal"] = focal_sources
        else:
            index = {n: k for k, n in enumerate(photo_set.names)}
            missing = [n for n in old.names if n not in index]
            if missing:
                raise RelposeError(
                    f"{register} has a camera for {missing[0]}, which is not in {folder}"
                )
            fixed = {index[n]: torch.as_tensor(old.R[k]) for k, n in enumerate(old.names)}
            res = register_rotations(
                model, images, fixed, seed=seed,
                samples=2000 if samples is None else samples, progress=bar,
            )
            res.settings["geometry"] = "off"  # registration uses the learned energies only
    meta = {"model": model_id(model) if model is not None else None, "solver": res.settings}
    cams = Cameras.object_facing(
        photo_set.names, res.rotations, widths, heights, distance=distance, focal=focal,
        confidence=res.confidence, meta=meta,
    )
    if old is not None:  # old cameras keep everything they had, not only their rotations
        pos = {n: k for k, n in enumerate(old.names)}
        for k, n in enumerate(cams.names):
            if n in pos:
                j = pos[n]
                cams.R[k], cams.t[k], cams.focal[k] = old.R[j], old.t[j], old.focal[j]
                cams.confidence[k] = old.confidence[j]
    write_cameras(cams, out, boxes=image_boxes(photo_set))
    if save_boxes is not None:
        write_bboxes(photo_set, save_boxes)
    if colmap is not None:
        from relpose_cli.export.colmap import write_colmap

        write_colmap(cams, colmap)
    if ply is not None:
        from relpose_cli.export.ply import write_ply

        write_ply(cams, ply)
    if not quiet:
        _report(cams, _gt_accuracy(photo_set, cams.R))
        console.print(f"wrote {out}", highlight=False)
