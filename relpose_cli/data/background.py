"""Whether a photo set's background stands still (a turntable capture) or moves (a walk around).

On a turntable the camera and the room stay put while the object turns: features off the
object then say "nothing moved", so geometry must use the object's masks only. When the camera
walks around the object, the background moves with the object's rotation and its features
help: on `posed/gold_cape` (N = 20) geometry inside the crop boxes reached Acc@30 1.00 against
0.63 inside the shrunk masks (docs/experiments.md, "Object-only features on a still
background").
The test: the normalised cross-correlation of two photos' grey 64-px copies over the pixels
outside both object boxes, median over all pairs. It was 1.00 on still-background renders and
0.01–0.69 on the walk-around sets (gold_cape, the CO3D frames); on the battery's renders
(bench/captures.py) 0.998–1.000 for the turntable and up to 0.94 for walk-arounds whose photos
are consecutive frames a few degrees apart, where the first threshold (0.9) took a walk-around
for a turntable. Before it, without boxes: the same correlation over each of the photos' four
border strips (`may_stand_still`); where none is above 0.9 the room moves and no box is needed
(1.000 on the turntable's draws, at most 0.81 on the battery's walk-arounds and real sets but
one CO3D chair, 0.96, and one RayDiffusion draw, 0.90: docs/experiments.md).
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from pathlib import Path

import numpy as np

SIDE = 64  # working size of the grey copies
STILL_NCC = 0.97  # median correlation above this: the background stands still
MIN_PIXELS = 64  # fewer common background pixels than this: a pair says nothing
STRIP = 0.1  # border strips' width, of the side (`border_correlation`)
BORDER_MOVING = 0.9  # no strip correlating above this: the background moves


def _grey(path: Path) -> np.ndarray:
    from PIL import Image

    from relpose_cli.data.autobox import read_small

    small = read_small(path)  # the copy the automatic boxes read (decoded once)
    img = Image.fromarray(small.pixels).convert("L").resize((SIDE, SIDE), Image.Resampling.BILINEAR)
    return np.asarray(img, np.float64)


def _background(box, size: tuple[int, int]) -> np.ndarray:
    """(SIDE, SIDE) bool: outside the object box (the whole image when there is none)."""
    keep = np.ones((SIDE, SIDE), bool)
    if box is not None:
        w, h = size
        x1, x2 = (int(np.clip(round(v * SIDE / w), 0, SIDE)) for v in (box[0], box[2]))
        y1, y2 = (int(np.clip(round(v * SIDE / h), 0, SIDE)) for v in (box[1], box[3]))
        keep[y1:y2, x1:x2] = False
    return keep


def background_correlation(paths: Sequence[Path], sizes: Sequence[tuple[int, int]],
                           boxes: Sequence | None) -> float | None:
    """Median over photo pairs of the background's normalised cross-correlation; None when no
    pair shares enough background pixels."""
    greys = [_grey(Path(p)) for p in paths]
    return _correlation(greys, [_background(boxes[k] if boxes is not None else None, sizes[k])
                                for k in range(len(paths))])


def _strips() -> list[np.ndarray]:
    """(SIDE, SIDE) bool masks of the copies' top, bottom, left and right border strips."""
    width = max(1, round(STRIP * SIDE))
    strips = [np.zeros((SIDE, SIDE), bool) for _ in range(4)]
    strips[0][:width], strips[1][-width:] = True, True
    strips[2][:, :width], strips[3][:, -width:] = True, True
    return strips


def border_correlation(paths: Sequence[Path]) -> float | None:
    """The highest over the four border strips of the photos' median correlation there (None
    when no pair says anything): where the room stands still it shows in some strip beside an
    object that fills the rest, with no box needed to find it."""
    greys = [_grey(Path(p)) for p in paths]
    values = [c for strip in _strips()
              if (c := _correlation(greys, [strip] * len(greys))) is not None]
    return max(values) if values else None


def may_stand_still(paths: Sequence[Path]) -> bool:
    """False only when every border strip of the photos moves (`border_correlation` at most
    BORDER_MOVING): a walk around, told without the automatic boxes that `still_background`
    needs, so a geometry solve that places every photo does not wait for them."""
    ncc = border_correlation(paths)
    return ncc is None or ncc > BORDER_MOVING


def _correlation(greys: Sequence[np.ndarray], backs: Sequence[np.ndarray]) -> float | None:
    """Median over photo pairs of the normalised cross-correlation of the grey copies over the
    pixels both `backs` keep; None when no pair shares MIN_PIXELS of them."""
    values = []
    for i in range(len(greys)):
        for j in range(i + 1, len(greys)):
            common = backs[i] & backs[j]
            if common.sum() < MIN_PIXELS:
                continue
            a, b = greys[i][common], greys[j][common]
            a, b = a - a.mean(), b - b.mean()
            denom = np.sqrt((a * a).sum() * (b * b).sum())
            values.append(float((a * b).sum() / denom) if denom > 0 else 1.0)
    # statistics, not np.median: numpy's median imports numpy.ma (10 ms) at its first call
    return statistics.median(values) if values else None


def still_background(paths: Sequence[Path], sizes: Sequence[tuple[int, int]],
                     boxes: Sequence | None) -> bool:
    """True when the photos' background stands still (see the module docstring)."""
    ncc = background_correlation(paths, sizes, boxes)
    return ncc is not None and ncc > STILL_NCC
