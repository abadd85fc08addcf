"""The pairwise table: every ordered pair's energies on a shared rotation grid, and scorers.

Backbone features are computed once per image; the first MLP layer splits into a pair half
(once per pair) and a rotation half (once per grid rotation, shared by all pairs), so a table
costs one small MLP pass per (pair, rotation). `compute_table` can also work coarse-to-fine: the
full grid at `coarse_level`, then only the children of each pair's best cells at each finer
level (unvisited fine cells inherit their parent's energy), which is how the default fast path
stays within seconds for 20 images.

Scorers here: `GridTableScorer` (tabulated energies, nearest grid rotation by a KD-tree on
quaternions) and `ModelScorer` (the MLP on arbitrary rotations, batched; it carries the table
for candidate modes, confidences and as a cheap pre-filter).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference.scorer import PairTerm, TableScorer
from relpose_cli.inference.solvers.modes import best_cells, top_modes

ProgressFn = Callable[[int, int], None]
MAX_BATCH = 1 << 16  # (pair, rotation) elements per MLP call: bounds memory to ~100 MB


def _quaternions(R: Tensor) -> np.ndarray:
    """(..., 3, 3) -> (M, 4) unit quaternions (w, x, y, z), any sign; Shepperd's method in numpy.

    Hot path of every table lookup, so no SVD re-orthogonalisation (inputs are rotations).
    """
    m = R.detach().double().reshape(-1, 9).numpy()
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.T
    c = np.stack(
        [
            [1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01],
            [m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20],
            [m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21],
            [m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22],
        ]
    )  # (4 cases, 4 components, M): row k is 4 q_k q when case k is the largest component
    best = np.argmax(np.stack([c[0, 0], c[1, 1], c[2, 2], c[3, 3]]), 0)
    q = c[best, :, np.arange(m.shape[0])]  # (M, 4)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


class QuaternionIndex:
    """Nearest rotation of a fixed set by geodesic angle: a KD-tree on ±quaternions."""

    def __init__(self, rotations: Tensor) -> None:
        q = _quaternions(rotations)
        self.size = len(q)
        self.tree = cKDTree(np.concatenate([q, -q], 0))

    def query(self, R: Tensor) -> Tensor:
        """(..., 3, 3) -> (...) long indices into the set."""
        if R.numel() == 0:
            return torch.zeros(R.shape[:-2], dtype=torch.long)
        _, idx = self.tree.query(_quaternions(R))
        return torch.from_numpy(idx % self.size).reshape(R.shape[:-2])


class GridTableScorer(TableScorer):
    """TableScorer with a KD-tree nearest lookup and batched `score_pairs`."""

    def __init__(self, grid: Tensor, energies: Tensor) -> None:
        super().__init__(grid, energies)
        self.index = QuaternionIndex(grid)

    def nearest(self, R: Tensor) -> Tensor:
        return self.index.query(R)

    def score_pairs(self, pairs: Sequence[tuple[int, int]], R: Tensor) -> Tensor:
        """Energies (P, Q) of R (P, Q, 3, 3) for `pairs` by nearest grid rotation."""
        i = torch.tensor([p[0] for p in pairs])[:, None]
        j = torch.tensor([p[1] for p in pairs])[:, None]
        return self.energies[i, j, self.nearest(R)]


@dataclass
class PairwiseTable:
    """energies (N, N, G) float32 of grid (G, 3, 3) as R_j_from_i for pair (i, j); diagonal 0."""

    grid: Tensor
    energies: Tensor
    evaluations: int = 0  # MLP (pair, rotation) evaluations it took

    @property
    def n(self) -> int:
        return self.energies.shape[0]

    def log_probs(self) -> Tensor:
        """(N, N, G) log-softmax over the grid (the grid is equal-volume, so these are masses)."""
        return torch.log_softmax(self.energies, -1)

    def best(self) -> tuple[Tensor, Tensor]:
        """Each pair's best grid index (N, N) and its probability (N, N) (diagonal 0)."""
        return best_cells(self.energies)

    def best_rotations(self) -> Tensor:
        """(N, N, 3, 3) float64 best R_j_from_i of every pair."""
        return self.grid.double()[self.best()[0]]

    def modes(self, m: int = 4, min_separation_deg: float = 30.0) -> Tensor:
        """(N, N, m) grid indices of each pair's top separated modes."""
        return top_modes(self.energies, self.grid, m, min_separation_deg)

    def scorer(self) -> GridTableScorer:
        return GridTableScorer(self.grid, self.energies)


def encode_images(
    model, images: Tensor, batch: int = 8, progress: ProgressFn | None = None,
) -> Tensor:
    """Backbone features (N, C) of images (N, 3, S, S), computed once per image."""
    out = []
    with torch.no_grad():
        for s in range(0, len(images), batch):
            out.append(model.encode(images[s : s + batch]))
            if progress is not None:
                progress(min(s + batch, len(images)), len(images))
    return torch.cat(out, 0)


def _pair_embeddings(model, features: Tensor, pairs: Sequence[tuple[int, int]]) -> Tensor | None:
    if not hasattr(model, "pair_embedding"):
        return None
    i = torch.tensor([p[0] for p in pairs])
    j = torch.tensor([p[1] for p in pairs])
    return model.pair_embedding(features[i], features[j])


def _children(coarse: Tensor, fine: Tensor) -> Tensor:
    """(Gc, C) fine-grid indices whose nearest coarse rotation is each coarse cell (padded)."""
    parent = QuaternionIndex(coarse).query(fine)
    order = torch.argsort(parent, stable=True)
    counts = torch.bincount(parent, minlength=len(coarse))
    width = int(counts.max())
    starts = torch.cumsum(counts, 0) - counts
    slot = torch.arange(width)[None].clamp(max=(counts[:, None] - 1).clamp(min=0))
    return order[(starts[:, None] + slot).clamp(max=len(fine) - 1)], parent


def compute_table(
    model,
    features: Tensor,
    level: int = 3,
    coarse_level: int | None = None,
    top_cells: int = 32,
    grid: Tensor | None = None,
    progress: ProgressFn | None = None,
    pair_term: PairTerm | None = None,
) -> PairwiseTable:
    """Energies of every ordered pair on the level-`level` HEALPix grid (or `grid`).

    With `coarse_level` < level, only the full coarse grid plus the children of each pair's
    `top_cells` best cells at every finer level are evaluated; other fine cells copy their
    parent's energy. `pair_term` adds its energies, blurred on the coarse grid to the grid's
    spacing (2x a level), where the nearest cell to a rotation is far off.
    """
    n = features.shape[0]
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    ii = torch.tensor([p[0] for p in pairs])
    jj = torch.tensor([p[1] for p in pairs])
    if grid is not None:
        levels = [grid]
    elif coarse_level is None or coarse_level >= level:
        levels = [healpix_grid(level)]
    else:
        levels = [healpix_grid(lv) for lv in range(coarse_level, level + 1)]
    pe = _pair_embeddings(model, features, pairs)
    total = len(pairs) * (len(levels[0]) + (len(levels) - 1) * top_cells * 10)
    done = 0  # MLP (pair, rotation) evaluations so far: progress and PairwiseTable.evaluations

    def run(p: Tensor, G: Tensor, R: Tensor) -> Tensor:
        """Energies (len(p), Q) of pairs p for rotations R (Q | len(p)×Q, 3, 3) of grid G."""
        nonlocal done
        q = R.shape[-3]
        step = max(1, MAX_BATCH // q)
        shared = None if pe is None or R.ndim != 3 else model.query_embedding(R)
        out = []
        for s in range(0, len(p), step):
            sel = p[s : s + step]
            Rs = R if R.ndim == 3 else R[s : s + step]
            if pe is not None:
                qe = shared if shared is not None else model.query_embedding(Rs)
                out.append(model.score(pe[sel], qe))
            else:
                out.append(model.energies(features[ii[sel]], features[jj[sel]], Rs))
            done += len(sel) * q
            if progress is not None:
                progress(min(done, total), total)
        return torch.cat(out, 0)

    allp = torch.arange(len(pairs))
    with torch.no_grad():
        E = run(allp, levels[0], levels[0])  # (P, G0)
        if pair_term is not None:
            E = E + pair_term.terms(ii, jj, levels[0], blur=2 ** (len(levels) - 1))
        for coarse, fine in zip(levels[:-1], levels[1:], strict=False):
            children, parent = _children(coarse, fine)
            top = E.topk(min(top_cells, E.shape[1]), -1).indices  # (P, T)
            idx = children[top].reshape(len(pairs), -1)  # (P, T·C) fine indices
            E = E[:, parent]
            if pe is not None:
                # rotation halves only for the fine cells some pair needs
                needed, slot = idx.unique(return_inverse=True)
                qe_fine = model.query_embedding(fine[needed], warp=False)
                step = max(1, MAX_BATCH // idx.shape[1])
                for s in range(0, len(pairs), step):
                    sel = allp[s : s + step]
                    E[sel[:, None], idx[sel]] = model.pair_energies(
                        pe[sel], fine[idx[sel]], qe_fine[slot[sel]])
                    done += len(sel) * idx.shape[1]
                    if progress is not None:
                        progress(min(done, total), total)
            else:
                E[allp[:, None], idx] = run(allp, fine, fine[idx])
            if pair_term is not None:
                E[allp[:, None], idx] += pair_term.terms(ii, jj, fine[idx])
    if progress is not None:
        progress(total, total)
    energies = torch.zeros(n, n, E.shape[1], dtype=torch.float32)
    energies[ii, jj] = E.float()
    return PairwiseTable(levels[-1].float(), energies, done)


class ModelScorer:
    """Scorer running the model's MLP on arbitrary rotations, batched over pairs and rotations.

    `features` (N, C) from `encode_images`. With a `table`, it also exposes `grid`/`energies`
    (modes, MST, confidence) and `coarse`, a table scorer solvers may use as a cheap pre-filter.
    Differentiable when called with gradients enabled (for gradient ascent).
    """

    def __init__(self, model, features: Tensor, table: PairwiseTable | None = None,
                 pair_term: PairTerm | None = None) -> None:
        self.model = model
        self.features = features
        self.pair_term = pair_term
        self.n = features.shape[0]
        self.evaluations = 0
        self._pe = None
        if hasattr(model, "pair_embedding"):
            with torch.no_grad():
                n = self.n
                i = torch.arange(n).repeat_interleave(n)
                j = torch.arange(n).repeat(n)
                self._pe = model.pair_embedding(features[i], features[j]).reshape(n, n, -1)
        self.table = table
        if table is not None:
            self.grid = table.grid
            self.energies = table.energies
            self.coarse = table.scorer()

    def score(self, i: int, j: int, R_j_from_i: Tensor) -> Tensor:
        return self.score_pairs([(i, j)], R_j_from_i[None])[0]

    def score_pairs(self, pairs: Sequence[tuple[int, int]], R: Tensor) -> Tensor:
        """Energies (P, Q) float64 of R (P, Q, 3, 3) for ordered pairs (P)."""
        P, Q = R.shape[:2]
        i = torch.tensor([p[0] for p in pairs])
        j = torch.tensor([p[1] for p in pairs])
        Rf = R.float()
        step = max(1, MAX_BATCH // max(P, 1))
        out = []
        for s in range(0, Q, step):
            chunk = Rf[:, s : s + step]
            if self._pe is not None:
                e = self.model.pair_energies(self._pe[i, j], chunk)
            else:
                e = self.model.energies(self.features[i], self.features[j], chunk)
            if self.pair_term is not None:
                e = e + self.pair_term.terms(i, j, chunk)
            out.append(e)
        self.evaluations += P * Q
        return torch.cat(out, 1).double()

