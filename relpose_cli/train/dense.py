"""Dense supervision for the warp term's features: where each cell of view i is seen in view j.

The warp energy (`model/warp.py`) scores a rotation by how similar each cell of image i's
spatial map is to the cell it lands in under a sphere proxy, so it is only as good as those
features' sense of "the same surface". The NLL trains them through one rotation label per pair.
A render with depth gives many more labels for free: for a grid of pixels (every POINT_STRIDE
px), the surface point each one sees and whether view j sees it too, and where
(`synthetic/correspondences.py`, with its depth test). `cell_counts` bins those matches by map
cell: entry [m, k] counts the visible points of cell m of view i that land in cell k of view j
(up to 16 a cell at stride 8 on a 5 x 5 map of 160 px). `cell_loss` is InfoNCE over every such
point: each labelled cell's unit feature must pick the cell its points land in among all cells
of view j, in the pair's correlation, the very matrix the warp term reads.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from relpose_cli.synthetic.correspondences import correspondences
from relpose_cli.synthetic.render import Camera

POINT_STRIDE = 8  # pixels between the labelled points (a 20 x 20 grid of a 160-px crop)
TEMPERATURE = 0.1  # of the cosine similarities in `cell_loss` (the warp term's own scale is ~12)


def cell_counts(depth: np.ndarray, cams: list[Camera], cells: int,
                stride: int = POINT_STRIDE) -> np.ndarray:
    """(V, V, cells², cells²) uint8 match counts of one sequence: entry [i, j, m, k] is how many
    labelled points of cell m of view i's cells x cells map (row-major) view j sees in its cell
    k; zero on the diagonal (i = j).

    depth: (V, S, S) camera z of the crops (inf off the object); cams: their crop cameras.
    """
    V, S = depth.shape[0], depth.shape[-1]
    n = cells * cells
    out = np.zeros((V, V, n, n), np.uint8)
    for i in range(V):
        for j in range(V):
            if i == j:
                continue
            c = correspondences(depth[i], cams[i], depth[j], cams[j], stride=stride)
            src = _cell_of(c.pixels_i[c.visible], S // cells, cells)
            dst = _cell_of(c.pixels_j[c.visible], S // cells, cells)
            np.add.at(out[i, j], (src, dst), 1)
    return out


def _cell_of(pixels: np.ndarray, cell_px: int, cells: int) -> np.ndarray:
    col = np.clip(np.floor(pixels[:, 0] / cell_px).astype(int), 0, cells - 1)
    row = np.clip(np.floor(pixels[:, 1] / cell_px).astype(int), 0, cells - 1)
    return row * cells + col


def cell_loss(maps_i: Tensor, maps_j: Tensor, counts: Tensor,
              temperature: float = TEMPERATURE) -> Tensor:
    """InfoNCE of every labelled point, through its cell: -Σ counts · log softmax over the cells
    of image j of the cell similarities, divided by the number of points (0 without any).

    maps_*: (P, C, n) unit feature columns of the pairs' two images; counts: (P, n, n), as
    `cell_counts` gives for each pair.
    """
    logits = torch.einsum("pcm,pcn->pmn", maps_i, maps_j) / temperature
    total = counts.sum()
    if float(total) == 0:
        return maps_i.sum() * 0.0
    return -(counts * torch.log_softmax(logits, -1)).sum() / total
