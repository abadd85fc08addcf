"""Dense votes: an energy term from descriptor matches, scored by two-view geometry (issue 17).

A render gives hundreds of matched cells a view pair where the NLL gives one rotation label; this
term turns such matches into an energy the solvers add to the model's.
- Per crop: the stride-8 hypercolumn of the ImageNet EfficientNet-Lite0 (`descriptors`), a
  descriptor head (unit 64-d, InfoNCE on render correspondences) and an objectness head (which of
  the 20 x 20 cells show the object; background cells would match each other and vote for no
  motion).
- Per ordered pair: mutual nearest neighbours among the object cells of both crops.
- Per candidate R_j_from_i: both cameras face the object's centre at unit distance
  (t = (0, 0, 1), the crop's own intrinsics), and the object fills a sphere of radius r that the
  crop frames (`CROP_SCALE`). A cell of i sees a point of its ray between depths 1 - r and 1 + r,
  whose image in j is a segment. A match is an outlier (uniform over the object's area in j) or
  lies within `tau` px of that segment, uniformly along it; the term is `weight` x the sum of the
  matches' log likelihoods. The 1/length factor matters: without it, long segments (big turns)
  would collect the most matches.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from relpose_cli.data.images import CROP_SCALE
from relpose_cli.errors import RelposeError
from relpose_cli.model.descriptors import (
    STRIDE,
    TAP_CHANNELS,
    TAPS,
    DescriptorHead,
    stack_taps,
    taps,
)

BUNDLED_HEADS = Path(__file__).resolve().parents[1] / "weights" / "dense-lite0-synthetic.pt"
FORMAT = "relpose.dense_heads/1"
WEIGHT = 0.1  # nats per unit of log likelihood, chosen on validation joint solves
TAU = 4.0  # px spread of a match around its segment (160-px crops)
OUTLIER = 0.5  # prior share of wrong matches
SHARPNESS = 20.0  # inverse temperature of the dual softmax that scores a match
MAX_ELEMENTS = 1 << 22  # (pair, rotation, match) elements per batch: bounds memory


class DenseHeads(nn.Module):
    """The descriptor head and the objectness head on the ImageNet hypercolumn.

    With `tuned`, the descriptor's hypercolumn takes its middle (stride-16) map from its own copy
    of the backbone blocks between the first two taps, fine-tuned for matching; the objectness
    head and the other two maps stay ImageNet's.
    """

    def __init__(self, tuned: bool = False) -> None:
        super().__init__()
        self.descriptor = DescriptorHead()
        self.objectness = nn.Sequential(
            nn.Conv2d(TAP_CHANNELS, 64, 1), nn.GELU(),
            nn.Conv2d(64, 64, 3, padding=1), nn.GELU(),
            nn.Conv2d(64, 1, 1),
        )
        self.tuned = tuned_blocks() if tuned else None

    def descriptors(self, maps: list[Tensor]) -> Tensor:
        """Unit descriptors (B, d, h, w) from the ImageNet taps (see `descriptors.taps`)."""
        if self.tuned is not None:
            maps = [maps[0], self.tuned(maps[0]), maps[2]]
        return self.descriptor(stack_taps(maps))


def tuned_blocks(backbone=None) -> nn.Sequential:
    """The blocks after the first tap up to the second one's, of `backbone` (default: an
    untrained EfficientNet-Lite0 of the same shape, for loading weights into)."""
    if backbone is None:
        from relpose_cli.model.backbone import EfficientNetLite0

        backbone = EfficientNetLite0(pretrained=False)
    return nn.Sequential(*copy.deepcopy(list(backbone.blocks[TAPS[0] + 1 : TAPS[1] + 1])))


def object_cells(on_object: np.ndarray, cells: int) -> np.ndarray:
    """(..., S, S) bool pixel masks -> (..., cells, cells) bool: most of the cell's pixels on."""
    *lead, h, w = on_object.shape
    k = h // cells
    blocks = on_object.reshape(*lead, cells, k, cells, k).mean((-3, -1))
    return blocks > 0.5


def save_heads(heads: DenseHeads, path: Path, meta: dict) -> None:
    """Write the heads as float16 (atomically: a temporary file, then a rename)."""
    state = {k: v.half() for k, v in heads.state_dict().items()}
    tmp = Path(path).with_suffix(".tmp")
    torch.save({"format": FORMAT, "state_dict": state, "meta": meta}, tmp)
    tmp.replace(path)


def load_heads(path: Path = BUNDLED_HEADS) -> DenseHeads:
    """The heads of a bundle written by `save_heads` (eval mode)."""
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        if data.get("format") != FORMAT:
            raise RelposeError(f"{path} is not a dense-heads file (format {data.get('format')!r})")
        state = {k: v.float() for k, v in data["state_dict"].items()}
        heads = DenseHeads(tuned=any(k.startswith("tuned.") for k in state))
        heads.load_state_dict(state)
    except RelposeError:
        raise
    except Exception as e:  # noqa: BLE001  (pickle, zip and key errors all mean "corrupt")
        raise RelposeError(f"cannot read the dense heads {path}: {e}") from None
    heads.meta = data.get("meta", {})  # type: ignore[attr-defined]
    return heads.eval()


def photo_crop_intrinsics(focal: float, box, width: int, height: int, size: int) -> np.ndarray:
    """K (3, 3) of the (size, size) crop of the square `box` (x1, y1, x2, y2) of a photo
    (width x height, principal point at its centre) with focal `focal` px."""
    x1, y1, x2, _ = (float(v) for v in box)
    s = size / (x2 - x1)
    return np.array([[focal * s, 0.0, (width / 2 - x1) * s],
                     [0.0, focal * s, (height / 2 - y1) * s],
                     [0.0, 0.0, 1.0]])


def mutual_matches(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Indices (K,) x2 of mutual nearest neighbours between unit descriptors a (d, n), b (d, m)."""
    if a.shape[1] == 0 or b.shape[1] == 0:
        empty = torch.zeros(0, dtype=torch.long)
        return empty, empty
    sim = a.T @ b
    fwd, bwd = sim.argmax(1), sim.argmax(0)
    keep = bwd[fwd] == torch.arange(len(fwd))
    return torch.nonzero(keep)[:, 0], fwd[keep]


def dual_softmax_scores(a: Tensor, b: Tensor, src: Tensor, dst: Tensor,
                        sharpness: float = SHARPNESS) -> Tensor:
    """Scores (K,) of matches src -> dst between unit descriptors a (d, n), b (d, m): softmax
    over b's cells times softmax over a's, of sharpness x cosine."""
    if len(src) == 0:
        return torch.zeros(0)
    sim = sharpness * (a.T @ b)
    return torch.softmax(sim, 1)[src, dst] * torch.softmax(sim, 0)[src, dst]


@dataclass
class DenseVotes:
    """Matches of every ordered pair, padded: src/dst pixels (N, N, K, 2), valid (N, N, K), and
    optionally each match's prior inlier probability (N, N, K) in place of 1 - OUTLIER."""

    src: Tensor
    dst: Tensor
    valid: Tensor
    K: Tensor  # (N, 3, 3) crop intrinsics
    size: int
    weight: float = WEIGHT
    tau: float = TAU
    inlier_prior: Tensor | None = None
    near: Tensor = field(init=False, repr=False)
    far: Tensor = field(init=False, repr=False)

    @property
    def n(self) -> int:
        return self.K.shape[0]

    def terms(self, ii: Tensor, jj: Tensor, R: Tensor, blur: float = 1.0) -> Tensor:
        """weight x log likelihood (P, Q) of pairs (ii, jj) (P,) under R_j_from_i: (Q, 3, 3)
        shared by every pair or (P, Q, 3, 3). blur widens the spread to blur x tau."""
        P, Q = len(ii), R.shape[-3]
        kmax = self.src.shape[2]
        out = torch.zeros(P, Q, dtype=torch.float32)
        if kmax == 0 or P == 0:
            return out
        step = max(1, MAX_ELEMENTS // (Q * kmax))
        for s in range(0, P, step):
            sel = slice(s, s + step)
            Rs = R.float() if R.ndim == 3 else R[sel].float()
            out[sel] = self._loglik(ii[sel], jj[sel], Rs, blur * self.tau)
        return self.weight * out

    def _loglik(self, ii: Tensor, jj: Tensor, R: Tensor, tau: float) -> Tensor:
        """Summed log likelihood (P, Q) of the pairs' matches, computed on the real matches
        only (M of them, not P x the padded count) and added up per pair."""
        P, Q = len(ii), R.shape[-3]
        p_idx, k_idx = torch.nonzero(self.valid[ii, jj], as_tuple=True)  # (M,) each
        out = torch.zeros(P, Q, dtype=torch.float32)
        if len(p_idx) == 0:
            return out
        pi, pj = ii[p_idx], jj[p_idx]
        K_j = self.K[pj]  # (M, 3, 3)
        fx, fy, cx, cy = (K_j[:, r, c, None] for r, c in ((0, 0), (1, 1), (0, 2), (1, 2)))
        ends = []
        for X in (self.near[pi, pj, k_idx], self.far[pi, pj, k_idx]):  # (M, 3)
            if R.ndim == 3:  # one GEMM: (M, 3) @ (3, Q·3)
                Y = (X @ R.reshape(-1, 3).T).reshape(-1, Q, 3)
            else:  # each match under its own pair's Q rotations
                Y = torch.einsum("mqab,mb->mqa", R[p_idx], X)
            z = (Y[..., 2] + 1).clamp(min=1e-6)  # + t: the centre at unit depth
            ends.append((fx * Y[..., 0] / z + cx, fy * Y[..., 1] / z + cy))  # (M, Q) x2
        (au, av), (bu, bv) = ends
        q = self.dst[pi, pj, k_idx]
        qu, qv = q[:, :1], q[:, 1:]
        du, dv = bu - au, bv - av
        length2 = du * du + dv * dv
        along = (((qu - au) * du + (qv - av) * dv) / length2.clamp(min=1e-9)).clamp(0, 1)
        eu, ev = qu - au - along * du, qv - av - along * dv
        root2pi = math.sqrt(2 * math.pi)
        inlier = torch.exp((eu * eu + ev * ev) * (-0.5 / tau**2)) / (
            root2pi * tau * (length2.sqrt() + root2pi * tau))
        area = math.pi * (self.size / (2 * CROP_SCALE)) ** 2
        if self.inlier_prior is None:
            odds = (1 - OUTLIER) / OUTLIER
        else:
            p = self.inlier_prior[pi, pj, k_idx][:, None].clamp(max=0.999)
            odds = p / (1 - p)
        # relative to "every match an outlier", so a match of prior 0 adds nothing
        return out.index_add_(0, p_idx, torch.log1p(odds * area * inlier))

    def __post_init__(self) -> None:
        """The two ends of each match's ray inside the object's sphere, in camera i's frame
        about the object's centre (they do not depend on the rotation)."""
        n = self.n
        Kinv = torch.linalg.inv(self.K.double()).float()
        f = self.K[:, 0, 0]
        fij = 0.5 * (f[:, None] + f[None, :])  # (N, N)
        r = torch.sin(torch.atan(self.size / (2 * CROP_SCALE * fij)))[..., None, None]
        ones = torch.ones_like(self.src[..., :1])
        ray = torch.cat([self.src, ones], -1) @ Kinv[:, None].transpose(-1, -2).expand(
            n, n, 3, 3)  # (N, N, K, 3), z = 1
        t = torch.tensor([0.0, 0.0, 1.0])
        self.near = (1 - r) * ray - t
        self.far = (1 + r) * ray - t


def describe(heads: DenseHeads, backbone, images: Tensor) -> tuple[Tensor, Tensor]:
    """Unit descriptors (N, d, n) and object-cell flags (N, n) of crops (N, 3, S, S)."""
    with torch.no_grad():
        maps = taps(backbone, images)
        desc = heads.descriptors(maps).flatten(2)
        obj = (heads.objectness(stack_taps(maps))[:, 0] > 0).flatten(1)
    return desc, obj


def build_votes(desc: Tensor, obj: Tensor, K: np.ndarray | Tensor, size: int,
                weight: float = WEIGHT, confidence: float | None = None,
                max_matches: int | None = None) -> DenseVotes:
    """Mutual matches among object cells for every ordered pair -> DenseVotes.

    confidence: each match's prior inlier probability is score / (score + confidence) of its
    dual-softmax score (None: 1 - OUTLIER for all). max_matches: keep a pair's best-scored ones.
    """
    n, cells = desc.shape[0], int(round(math.sqrt(desc.shape[-1])))
    scored = confidence is not None or max_matches is not None
    pairs: dict[tuple[int, int], tuple[Tensor, Tensor, Tensor | None]] = {}
    for i in range(n):
        for j in range(i + 1, n):
            ia, ib = torch.nonzero(obj[i])[:, 0], torch.nonzero(obj[j])[:, 0]
            a, b = desc[i][:, ia], desc[j][:, ib]
            s, d = mutual_matches(a, b)
            score = dual_softmax_scores(a, b, s, d) if scored else None
            if max_matches is not None and len(s) > max_matches:
                best = score.topk(max_matches).indices
                s, d, score = s[best], d[best], score[best]
            pairs[i, j] = (ia[s], ib[d], score)
            pairs[j, i] = (ib[d], ia[s], score)
    kmax = max((len(v[0]) for v in pairs.values()), default=0)
    src = torch.zeros(n, n, kmax, 2)
    dst = torch.zeros(n, n, kmax, 2)
    valid = torch.zeros(n, n, kmax, dtype=torch.bool)
    prior = torch.zeros(n, n, kmax) if confidence is not None else None
    for (i, j), (a, b, score) in pairs.items():
        k = len(a)
        src[i, j, :k] = cell_pixels(a, cells)
        dst[i, j, :k] = cell_pixels(b, cells)
        valid[i, j, :k] = True
        if prior is not None:
            prior[i, j, :k] = score / (score + confidence)
    return DenseVotes(src, dst, valid, torch.as_tensor(np.asarray(K), dtype=torch.float32),
                      size, weight, inlier_prior=prior)


def cell_pixels(idx: Tensor, cells: int) -> Tensor:
    """Pixel centres (K, 2) (u, v) of flat cell indices."""
    return torch.stack([idx % cells, idx // cells], 1).float() * STRIDE + STRIDE / 2
