"""`relpose solve DIR --out cams.json`: camera rotations for a folder of photos of one object."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, TypeVar

import numpy as np
import typer
from rich.table import Table

from relpose_cli.cli.common import console, handle_errors, progress
from relpose_cli.errors import RelposeError
from relpose_cli.inference.options import SolveOptions

GEOMETRY_CROP = 32  # crop size under --geometry only (no network looks at the crops)
T = TypeVar("T")


def _check_parent(path: Path | None, what: str) -> None:
    """Fail before the long computation when an output cannot be written."""
    if path is None:
        return
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise RelposeError(f"cannot write {what} {path}: folder {parent} does not exist")
    if path.is_dir() and what != "COLMAP folder":
        raise RelposeError(f"cannot write {what} {path}: it is a folder")


def _check_scalars(distance: float, focal: float | None) -> None:
    if not (distance > 0 and math.isfinite(distance)):
        raise RelposeError(f"--distance must be a positive number, got {distance}")
    if focal is not None and not (focal > 0 and math.isfinite(focal)):
        raise RelposeError(f"--focal must be a positive number of pixels, got {focal}")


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


def _reconstruction(photo_set, prior: np.ndarray | None, seed: int, bar):
    """pycolmap's reconstruction of the photos: keypoints on the whole photos (on the object
    only when the background stands still), the shared camera started at a known focal."""
    from relpose_cli.data.folder import keypoint_region
    from relpose_cli.inference.colmap_engine import reconstruct

    task = bar.add_task("COLMAP reconstruction", total=None)
    start = None  # one shared camera takes one focal: a known one when the photos agree on it
    if prior is not None and np.ptp(prior) <= 0.01 * np.median(prior):
        start = float(np.median(prior))
    boxes, masks = keypoint_region(photo_set)
    recon = reconstruct(photo_set.paths, photo_set.sizes, boxes, photo_set.orientations,
                        seed=seed, masks=masks, focal=start)
    bar.update(task, total=1, completed=1)
    return recon


def _check_checkpoint_file(path: Path) -> None:
    """Fail now, without torch, on a checkpoint that is missing or that no PyTorch file can be:
    torch.save writes a zip archive, older PyTorch a pickle (first byte 0x80)."""
    if not path.is_file():
        raise RelposeError(f"checkpoint not found: {path}")
    with open(path, "rb") as f:
        head = f.read(4)
    if not (head.startswith(b"PK\x03\x04") or head[:1] == b"\x80"):
        raise RelposeError(f"cannot read checkpoint {path}: not a valid PyTorch file "
                           "(neither a zip archive nor a pickle)")


class _Beside:
    """`work()` started in a daemon thread now, its value (or its exception) at `result()`.
    OpenCV and pycolmap release the GIL, so the reconstruction shares the cores with the torch
    import, the model and its pairwise table, which run meanwhile in the caller's thread."""

    def __init__(self, work: Callable[[], T]) -> None:
        self._done: dict[str, object] = {}

        def run() -> None:
            try:
                self._done["value"] = work()
            except BaseException as e:  # noqa: BLE001 - re-raised in the caller's thread
                self._done["error"] = e

        self._thread = threading.Thread(target=run, name="colmap", daemon=True)
        self._thread.start()

    def result(self):
        self._thread.join()
        if "error" in self._done:
            raise self._done["error"]  # type: ignore[misc]
        return self._done["value"]


def _final_focal(photo_set, recon, prior: np.ndarray | None, source: str
                 ) -> tuple[np.ndarray | None, str]:
    """The focal to write: a known one (--focal, EXIF), else COLMAP's shared focal when it is
    plausible (refined by the mapper when it registered enough images, else the view graph's
    self-calibration, else the bundle adjustment of the calibration's check mapper, which
    builds a model where the main mapper may not), else None (the default field of view)."""
    from relpose_cli.inference.pipeline import MIN_REGISTERED

    if prior is not None or recon is None:
        return prior, source
    longest = max(max(size) for size in photo_set.sizes)

    def plausible(f: float | None) -> bool:  # fields of view between ~10° and ~100°
        return f is not None and 0.4 * longest <= f <= 6 * longest

    if len(recon.rotations) >= MIN_REGISTERED and plausible(recon.focal):
        return np.full(len(photo_set), float(recon.focal)), "colmap"
    for f in (recon.calibrated_focal, recon.bundle_adjusted_focal):
        if plausible(f):
            return np.full(len(photo_set), float(f)), "colmap"
    return None, "default"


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


def _report(cams, acc: dict[float, float] | None, focal_source: str) -> None:
    import torch

    from relpose_cli.geometry.cameras import DEFAULT_FOV_DEG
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
    f = np.unique(np.round(cams.focal, 1))
    shown = f"{f[0]:.1f} px" if len(f) == 1 else f"{f.min():.1f}–{f.max():.1f} px"
    sources = {"option": "--focal", "exif": "EXIF", "colmap": "COLMAP self-calibration",
               "default": f"default {DEFAULT_FOV_DEG:g}° field of view"}
    console.print(f"focal: {shown} ({sources[focal_source]})", highlight=False)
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
        float | None, typer.Option(help="Focal length in pixels (default: EXIF, else COLMAP's "
                                   "self-calibration, else a 60° field of view).")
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
        typer.Option(help="auto = pycolmap's reconstruction of the photos (features on the "
                     "whole photos, on the object only when the background stands still): the "
                     "cameras it registers are kept and the learned "
                     "energies place the rest (learned only where it registers fewer than 3); "
                     "off = learned only; only = the reconstruction alone (no model; images it "
                     "leaves out keep the identity)."),
    ] = "auto",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress or table.")] = False,
) -> None:
    """Recover camera rotations of the photos in DIR and write cams.json (+ COLMAP / PLY)."""
    # torch is imported only once the photos' geometry runs beside it (`_Beside`)
    from relpose_cli.data.autobox import check_mode
    from relpose_cli.data.folder import image_boxes, load_crops, load_photo_set, write_bboxes
    from relpose_cli.export.json_io import read_cameras, write_cameras
    from relpose_cli.geometry.cameras import Cameras

    geometry = {"colmap": "auto"}.get(geometry, geometry)  # the name it had while experimental
    opts = SolveOptions(method=method, seed=seed, iterations=iterations, samples=samples,
                        faithful=faithful, grid_level=grid_level, coarse_level=coarse_level,
                        geometry=geometry).validate()
    _check_scalars(distance, focal)
    if register is not None and geometry == "only":
        raise RelposeError("--geometry only cannot be combined with --register")
    box = check_mode(box)
    _check_parent(out, "output")
    _check_parent(save_boxes, "box file")
    _check_parent(ply, "PLY file")
    _check_parent(colmap, "COLMAP folder")
    if colmap is not None and colmap.exists() and not colmap.is_dir():
        raise RelposeError(f"--colmap {colmap} exists and is not a folder")
    if weights is not None and geometry != "only":
        _check_checkpoint_file(weights)  # before the geometry starts
    old = read_cameras(register) if register is not None else None
    photo_set = load_photo_set(folder, bboxes=bboxes, masks=masks, box=box)
    prior, focal_source = known_focal(photo_set, focal)

    with progress(quiet) as bar:
        recon = None
        colmap_job = (_Beside(lambda: _reconstruction(photo_set, prior, seed, bar))
                      if old is None and geometry != "off" else None)
        import torch

        from relpose_cli.data.images import to_tensor
        from relpose_cli.inference.pipeline import (
            build_scorer,
            colmap_hybrid_rotations,
            colmap_only_rotations,
            estimate_rotations,
            register_rotations,
        )
        from relpose_cli.model.weights import load_model, model_id

        # --geometry only needs no network: the crops only give N and the sizes then
        model = load_model(weights) if geometry != "only" else None
        crops = load_crops(photo_set, model.image_size if model is not None else GEOMETRY_CROP)
        images = to_tensor([c.image for c in crops])
        widths = [c.width for c in crops]
        heights = [c.height for c in crops]
        if colmap_job is not None and geometry == "auto":
            scorer = build_scorer(model, images, opts, progress=bar)
            recon = colmap_job.result()
            res = colmap_hybrid_rotations(model, images, recon, opts, progress=bar, scorer=scorer)
        elif colmap_job is not None:
            recon = colmap_job.result()
            res = colmap_only_rotations(recon, len(photo_set))
        elif old is None:
            res = estimate_rotations(model, images, opts, progress=bar)
        else:
            index = {n: k for k, n in enumerate(photo_set.names)}
            missing = [n for n in old.names if n not in index]
            if missing:
                raise RelposeError(
                    f"{register} has a camera for {missing[0]}, which is not in {folder}"
                )
            fixed = {index[n]: torch.as_tensor(old.R[k]) for k, n in enumerate(old.names)}
            res = register_rotations(model, images, fixed, opts, progress=bar)
            res.settings["geometry"] = "off"  # registration uses the learned energies only
    focal_px, focal_source = _final_focal(photo_set, recon, prior, focal_source)
    res.settings["focal_source"] = focal_source
    meta = {"model": model_id(model) if model is not None else None, "solver": res.settings}
    cams = Cameras.object_facing(
        photo_set.names, res.rotations, widths, heights, distance=distance, focal=focal_px,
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
        _report(cams, _gt_accuracy(photo_set, cams.R), focal_source)
        console.print(f"wrote {out}", highlight=False)
