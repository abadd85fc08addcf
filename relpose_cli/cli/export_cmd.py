"""`relpose export`: convert cams.json to COLMAP, PLY frusta, transforms.json, PNG or HTML."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from relpose_cli import api
from relpose_cli.cli.common import console, handle_errors
from relpose_cli.errors import RelposeError
from relpose_cli.geometry.cameras import Cameras

WRITERS = ("json", "colmap", "ply", "nerfstudio", "plot", "html")
READERS = ("json", "colmap")


def _read(source: Path, kind: str) -> Cameras:
    if kind == "colmap":
        from relpose_cli.export.colmap import read_colmap

        return read_colmap(source)
    from relpose_cli.export.json_io import read_cameras

    if source.is_dir():
        raise RelposeError(f"{source} is a folder; give a cams.json (or use --from colmap)")
    return read_cameras(source)


def _check_out(out: Path, to: str, force: bool) -> None:
    if to == "colmap":
        if out.exists() and not out.is_dir():
            raise RelposeError(f"{out} is a file; a COLMAP model needs a folder")
        if out.is_dir() and any(out.iterdir()) and not force:
            raise RelposeError(f"{out} exists and is not empty (use --force to overwrite)")
        return
    if out.is_dir():
        raise RelposeError(f"{out} is a folder; give a file name for --to {to}")
    if out.exists() and not force:
        raise RelposeError(f"{out} exists (use --force to overwrite)")
    if not out.parent.is_dir():
        raise RelposeError(f"cannot write {out}: folder {out.parent} does not exist")


@handle_errors
def command(
    source: Annotated[
        Path, typer.Argument(help="cams.json from `relpose solve` (or a COLMAP text model folder "
                                  "with --from colmap).", show_default=False)
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Output file (folder for colmap).",
                                      show_default=False)],
    to: Annotated[
        str | None,
        typer.Option("--to", help="Output format: colmap | ply | nerfstudio | plot | html | json "
                                  "(default json with --from colmap)."),
    ] = None,
    from_: Annotated[
        str, typer.Option("--from", help="Input format: json (cams.json) | colmap (text model).")
    ] = "json",
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing output.")] = False,
    shared_camera: Annotated[
        bool, typer.Option("--shared-camera", help="colmap: one camera for all images "
                                                   "(sizes and focals must match).")
    ] = False,
    binary: Annotated[
        bool, typer.Option("--binary", help="colmap: write .bin files (needs pycolmap).")
    ] = False,
    scale: Annotated[
        float | None,
        typer.Option("--scale", help="ply/plot/html: frustum depth in world units "
                                     "(default 0.25 x camera distance)."),
    ] = None,
    points: Annotated[
        bool, typer.Option("--points/--no-points",
                           help="colmap, html: the 2D and 3D points of the photos' geometry, "
                                "when `relpose solve` kept its model beside cams.json "
                                "(<stem>.sparse/).")
    ] = True,
    images_root: Annotated[
        Path | None,
        typer.Option("--images-root", help="nerfstudio: folder of the photos, file_path is made "
                                           "relative to it; plot, html: thumbnails from it "
                                           "(html default: beside cams.json)."),
    ] = None,
    gt: Annotated[
        Path | None,
        typer.Option("--gt", help="html: ground-truth cameras_gt.json drawn beside the estimate "
                                  "(default: the photo folder's, if any)."),
    ] = None,
    thumb: Annotated[
        int, typer.Option("--thumb", help="html: photo size on the page, px on the long side.")
    ] = 256,
) -> None:
    """Export cameras (cams.json) to COLMAP, PLY frusta, nerfstudio, a PNG plot or HTML."""
    kind = from_.lower()
    if kind not in READERS:
        raise RelposeError(f"unknown input format {from_!r} (choose from {', '.join(READERS)})")
    if to is None:
        if kind == "json":
            raise RelposeError(f"choose an output format with --to ({' | '.join(WRITERS[1:])})")
        to = "json"
    to = to.lower()
    if to not in WRITERS:
        raise RelposeError(f"unknown output format {to!r} (choose from {', '.join(WRITERS)})")
    if (shared_camera or binary) and to != "colmap":
        raise RelposeError("--shared-camera and --binary only apply to --to colmap")
    if (gt is not None or thumb != 256) and to != "html":
        raise RelposeError("--gt and --thumb only apply to --to html")
    if scale is not None and not scale > 0:
        raise RelposeError(f"--scale must be positive, got {scale}")
    cams = _read(source, kind)
    _check_out(out, to, force)
    path = api.export(cams, to, out, scale=scale, images_root=images_root,
                      shared_camera=shared_camera, binary=binary,
                      source=source if kind == "json" else None, points=points, gt=gt,
                      thumb=thumb)
    console.print(f"wrote {to} ({len(cams)} cameras) to {path}", highlight=False)
