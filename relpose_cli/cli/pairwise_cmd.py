"""`relpose pairwise IMG1 IMG2`: the distribution of the relative rotation of two photos."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import numpy as np
import typer
from rich.table import Table

from relpose_cli import api
from relpose_cli.cli.common import console, handle_errors
from relpose_cli.errors import RelposeError

if TYPE_CHECKING:  # torch loads when the command runs, not for `relpose --help`
    import torch


def _load_rotation_file(path: Path, what: str) -> torch.Tensor:
    """A .npy array or a JSON list of (3, 3) matrices -> (Q, 3, 3) float32."""
    try:
        arr = np.load(path) if path.suffix == ".npy" else np.asarray(json.loads(path.read_text()))
    except FileNotFoundError:
        raise RelposeError(f"{what} file not found: {path}") from None
    except (ValueError, OSError) as e:
        raise RelposeError(f"cannot read {what} file {path}: {e}") from None
    arr = np.asarray(arr, dtype=np.float64)
    if arr.shape == (3, 3):
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1:] != (3, 3):
        raise RelposeError(f"{what} file {path}: expected shape (Q, 3, 3), got {arr.shape}")
    dets = np.linalg.det(arr)
    if not np.allclose(dets, 1.0, atol=1e-3):
        raise RelposeError(f"{what} file {path}: not rotation matrices (det = {dets.min():.3f})")
    import torch

    return torch.from_numpy(arr).float()


def _parse_box(text: str | None, option: str) -> tuple[float, float, float, float] | None:
    """'x1,y1,x2,y2' in pixels -> a box tuple (None stays None)."""
    if text is None:
        return None
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 4:
        raise RelposeError(f"{option} must be x1,y1,x2,y2 in pixels, got {text!r}")
    return tuple(values)  # type: ignore[return-value]


@handle_errors
def command(
    image1: Annotated[Path, typer.Argument(help="First photo.")],
    image2: Annotated[Path, typer.Argument(help="Second photo.")],
    samples: Annotated[int, typer.Option(help="Uniform random rotations to evaluate.")] = 50000,
    grid: Annotated[
        int | None,
        typer.Option(help="Use the HEALPix grid of this level instead of samples (3 = 36,864)."),
    ] = None,
    weights: Annotated[
        Path | None, typer.Option(help="Checkpoint (ours or official RelPose); default: bundled.")
    ] = None,
    json_out: Annotated[
        Path | None,
        typer.Option("--json", help="Write modes, entropy (and --rotations scores) here."),
    ] = None,
    plot: Annotated[
        Path | None, typer.Option(help="Write the paper-style distribution plot (PNG).")
    ] = None,
    gt: Annotated[
        Path | None,
        typer.Option(help="Ground-truth R_2_from_1 (.npy or JSON 3x3) drawn as an open circle."),
    ] = None,
    rotations: Annotated[
        Path | None,
        typer.Option(help="Score these rotations (Q,3,3) R_2_from_1 (.npy); results go to --json."),
    ] = None,
    box1: Annotated[
        str | None, typer.Option(help="Object box in image 1, x1,y1,x2,y2 pixels (default: --box).")
    ] = None,
    box2: Annotated[
        str | None, typer.Option(help="Object box in image 2, x1,y1,x2,y2 pixels (default: --box).")
    ] = None,
    box: Annotated[
        str, typer.Option("--box", help="Without --box1/--box2: auto = estimate the object box "
                          "(whole image where implausible); whole = the whole image.")
    ] = "auto",
    top: Annotated[int, typer.Option(help="Modes to list.")] = 5,
    nms: Annotated[float, typer.Option(help="Non-maximum suppression radius in degrees.")] = 15.0,
    seed: Annotated[int, typer.Option(help="Seed of the random rotations.")] = 0,
) -> None:
    """How are two photos of one object rotated relative to each other? (P(R | I1, I2))"""
    import torch

    from relpose_cli.export.distribution_plot import plot_distribution
    from relpose_cli.geometry.rotations import euler_yaw_pitch_roll, matrix_to_axis_angle
    from relpose_cli.inference.distribution import find_modes
    from relpose_cli.io import write_text_atomic

    for p in (image1, image2):  # before the rotation files, as the user listed them
        if not p.is_file():
            raise RelposeError(f"image not found: {p}")
    gt_R = _load_rotation_file(gt, "--gt")[0] if gt else None
    query = _load_rotation_file(rotations, "--rotations") if rotations else None
    res = api.pairwise(image1, image2, weights, _parse_box(box1, "--box1"),
                       _parse_box(box2, "--box2"), box, samples, grid, seed, query)
    dist, crops, rots = res.distribution, res.crops, res.distribution.rotations
    modes = find_modes(dist, nms, top)

    table = Table(
        title=f"P(R_2_from_1 | {image1.name}, {image2.name})  entropy {dist.entropy:.2f} nats"
    )
    for col in ("mode", "probability", "yaw°", "pitch°", "roll°", "angle°", "axis"):
        table.add_column(col, justify="right")
    out_modes = []
    for k, m in enumerate(modes):
        ypr = torch.rad2deg(euler_yaw_pitch_roll(m.rotation.double())).tolist()
        aa = matrix_to_axis_angle(m.rotation.double())
        angle = float(aa.norm())
        axis = (aa / angle).tolist() if angle > 1e-9 else [0.0, 0.0, 1.0]
        table.add_row(
            str(k + 1),
            f"{m.probability:.3f}",
            *(f"{v:.1f}" for v in ypr),
            f"{math.degrees(angle):.1f}",
            "(" + ", ".join(f"{v:.2f}" for v in axis) + ")",
        )
        out_modes.append(
            {
                "R_2_from_1": m.rotation.double().tolist(),
                "probability": m.probability,
                "angle_deg": math.degrees(angle),
                "axis": axis,
                "yaw_pitch_roll_deg": ypr,
            }
        )
    console.print(table)

    result = {
        "image1": str(image1),
        "image2": str(image2),
        "convention": "R_2_from_1, OpenCV",
        "samples": len(rots),
        "modes": out_modes,
        "entropy": dist.entropy,
        "probability_sum": float(dist.probs.sum()),
    }
    if res.query is not None:
        result["rotations"] = res.query
    if json_out:
        write_text_atomic(json_out, json.dumps(result, indent=2))
    if plot:
        plot_distribution(
            rots,
            dist.probs,
            plot,
            gt=gt_R,
            images=(crops[0], crops[1]),
            title=f"{image1.name} → {image2.name}",
        )
