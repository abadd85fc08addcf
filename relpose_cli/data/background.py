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
for a turntable.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

SIDE = 64  # working size of the grey copies
STILL_NCC = 0.97  # median correlation above this: the background stands still
MIN_PIXELS = 64  # fewer common background pixels than this: a pair says nothing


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
    backs = [_background(boxes[k] if boxes is not None else None, sizes[k])
             for k in range(len(paths))]
    values = []
    for i in range(len(paths)):
        for j in range(i + 1, len(paths)):
            common = backs[i] & backs[j]
            if common.sum() < MIN_PIXELS:
                continue
            a, b = greys[i][common], greys[j][common]
            a, b = a - a.mean(), b - b.mean()
            denom = np.sqrt((a * a).sum() * (b * b).sum())
            values.append(float((a * b).sum() / denom) if denom > 0 else 1.0)
    return float(np.median(values)) if values else None


def still_background(paths: Sequence[Path], sizes: Sequence[tuple[int, int]],
                     boxes: Sequence | None) -> bool:
    """True when the photos' background stands still (see the module docstring)."""
    ncc = background_correlation(paths, sizes, boxes)
    return ncc is not None and ncc > STILL_NCC
