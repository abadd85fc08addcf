"""Epipolar energy: how well a candidate rotation explains dense descriptor matches of two crops.

With the project's object-facing cameras (object at the world origin inside a sphere of radius
`radius`, each camera at t = (0, 0, d) looking at it) and the crops' normalised focal length
(pixels x 2 / crop side, so the crop spans [-1, 1]), a candidate R_j_from_i fixes the epipolar
geometry. The ray of a cell of image i can meet the object only where it crosses the bounding
sphere; that piece of the ray projects into image j as a segment of the cell's epipolar line.
The term is, for every cell of i whose ray meets the sphere, a soft maximum (temperature τ) of
the descriptor similarity along its segment, averaged over those cells, in both directions:

    E(R) = ½ [ mean_m τ log Σ_k exp(s_m(x_mk(R)) / τ) + (same from j to i under Rᵀ) ]

where s_m(x) is the similarity of cell m's descriptor with image j's descriptor map bilinearly
sampled at x. Unlike the sphere-proxy warp (`model/warp.py`), which assumes the surface point
of every cell, this needs no shape prior beyond the bounding sphere; with depth it would be the
exact two-view constraint, and the segment is what remains of it without depth.

Everything is computed from the (M, h·w) similarity matrix of a pair, so the descriptor head,
its resolution and its training are independent of this module.

Measured with ideal descriptors (each cell encodes the 3D point it sees; tests/test_epipolar.py)
on a 20 x 20 grid of a 160-px crop: the truth beats every rotation 30° or more away at 30° and
150° baselines, but at 90° the energy is nearly flat (rotations 12–31° away score as high),
since about half the cells are hidden in the other view and the rest can slide along long
segments; and one pair over the 4,608 rotations of HEALPix level 2 takes 10–20 s on a CPU core.
Neither is good enough for the coarse-to-fine table yet: see the issue notes.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from relpose_cli.model.warp import cell_centres

SAMPLES = 8  # points along each segment
FILL = 1 / 1.15  # the bounding sphere's radius in crop units: the crop is the object box x 1.15


def object_distance(focal: float, fill: float = FILL, radius: float = 1.0) -> float:
    """Camera distance d at which a sphere of `radius` spans `fill` of a crop of this focal."""
    # the sphere's silhouette half-angle a has sin a = r / d; the crop shows tan a = fill / f
    return radius * math.sqrt(1.0 + (focal / fill) ** 2)


def segment_points(R: Tensor, size: int, focal: float, samples: int = SAMPLES,
                   radius: float = 1.0, fill: float = FILL) -> tuple[Tensor, Tensor]:
    """Where the bounding-sphere piece of each cell's ray of image i lands in image j.

    R: (Q, 3, 3) R_j_from_i. Returns normalised crop coordinates (Q, M, S, 2) in image j of the
    size² cells of image i (M = size², S = samples) and their validity (Q, M, S) bool: the ray
    meets the sphere, and the point is in front of camera j and inside its crop.
    """
    d = object_distance(focal, fill, radius)
    xy = cell_centres(size).to(R)
    ray = torch.cat([xy / focal, torch.ones_like(xy[:, :1])], -1)  # (M, 3), z = 1
    # |s·ray - c|² = r² with the centre c = (0, 0, d) in camera i: s² |ray|² - 2 s d + d² - r² = 0
    a = (ray**2).sum(-1)
    disc = d**2 - a * (d**2 - radius**2)
    hits = disc > 0
    root = disc.clamp(min=0).sqrt()
    near, far = (d - root) / a, (d + root) / a
    u = (torch.arange(samples, dtype=R.dtype, device=R.device) + 0.5) / samples
    s = near[:, None] + (far - near)[:, None] * u  # (M, S)
    X = s[..., None] * ray[:, None, :]  # points in camera i
    t = X.new_tensor([0.0, 0.0, d])
    Xj = torch.einsum("qab,msb->qmsa", R, X - t) + t  # x_j = R (x_i - t) + t
    z = Xj[..., 2]
    p = focal * Xj[..., :2] / z.clamp(min=1e-6)[..., None]
    valid = hits[None, :, None] & (z > 1e-6) & (p.abs() <= 1).all(-1)
    return p, valid


def _sample_rows(sim: Tensor, p: Tensor, size: int) -> Tensor:
    """Bilinear samples of each source cell's row of `sim` at its own points.

    sim: (P, M, size²) similarities of image i's cells with image j's; p: (Q, M, S, 2)
    normalised coordinates in j. Returns (P, Q, M, S).
    """
    P, M, n = sim.shape
    g = (p + 1) * (size / 2) - 0.5  # continuous cell coordinates (col, row)
    g0 = g.floor()
    f = g - g0
    out = sim.new_zeros((P,) + p.shape[:-1])
    flat = sim.reshape(P, -1)
    rows = torch.arange(M, device=sim.device)[None, :, None] * n
    for dx in (0, 1):
        for dy in (0, 1):
            c = g0[..., 0].long() + dx
            r = g0[..., 1].long() + dy
            w = (f[..., 0] if dx else 1 - f[..., 0]) * (f[..., 1] if dy else 1 - f[..., 1])
            inside = (c >= 0) & (c < size) & (r >= 0) & (r < size)
            idx = rows + r.clamp(0, size - 1) * size + c.clamp(0, size - 1)  # (Q, M, S)
            vals = flat[:, idx.reshape(-1)].reshape(out.shape)
            out = out + vals * (w * inside)[None]
    return out


def one_way(sim: Tensor, R: Tensor, size: int, focal: float, tau: float,
            samples: int = SAMPLES) -> Tensor:
    """(P, M, M) similarities, (Q, 3, 3) rotations -> (P, Q) mean soft maximum along segments."""
    p, valid = segment_points(R, size, focal, samples)
    vals = _sample_rows(sim, p, size) / tau
    vals = vals.masked_fill(~valid[None], float("-inf"))
    soft = tau * torch.logsumexp(vals, -1)  # (P, Q, M); -inf where a cell's segment is unseen
    seen = valid.any(-1)[None].expand_as(soft)
    total = torch.where(seen, soft, torch.zeros_like(soft)).sum(-1)
    return total / seen.sum(-1).clamp(min=1)


def epipolar_energy(desc_i: Tensor, desc_j: Tensor, R: Tensor, focal: float, tau: float = 0.1,
                    samples: int = SAMPLES, chunk: int = 512) -> Tensor:
    """Epipolar energies (P, Q) of rotations R_j_from_i (Q, 3, 3) for descriptor maps.

    desc_i, desc_j: (P, C, size, size) unit-length descriptors of the two crops; focal: the
    crops' normalised focal length (both crops alike).
    """
    size = desc_i.shape[-1]
    a, b = desc_i.flatten(2), desc_j.flatten(2)
    sim_ij = torch.einsum("pcm,pcn->pmn", a, b)
    sim_ji = sim_ij.transpose(1, 2).contiguous()
    out = []
    for R_part in R.split(chunk):
        fwd = one_way(sim_ij, R_part, size, focal, tau, samples)
        bwd = one_way(sim_ji, R_part.transpose(-1, -2), size, focal, tau, samples)
        out.append((fwd + bwd) / 2)
    return torch.cat(out, 1)
