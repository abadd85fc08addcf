"""Batch evaluation: sample N frames per sequence, run every method, score every ordered pair.

The protocol of the paper (Sec. 4.1): for N in {3, 5, 10, 20} frames per sequence (uniform or
random sampling), the error of every ordered pair's relative rotation; Acc@15 / Acc@30 per
sequence, averaged per category, then the unweighted mean over categories (seen / unseen).
Also "novel-view" registration: N views with ground-truth cameras plus one new view to place.

The estimator is a parameter (`Estimator`: views + method name -> rotations), so the protocol is
tested with fakes and the same code runs the network, the regression baseline and COLMAP
(`estimators`). Rows become tables and shards merge in `results`; datasets other than CO3D are
in `datasets`, reports in `reports`.

The geometry methods ("hybrid" = `relpose solve`'s default: pycolmap's reconstruction, its
cameras kept and the learned energies placing the rest; "geometry-only" = that reconstruction
alone; see relpose_cli.inference.colmap_engine) also get the full frames and their object boxes
(`Views.frames / boxes`, `load_geometry_views`): file-backed datasets (CO3D, folders) read the
full photos and take the square crop box the network crop uses (seq.boxes, else the mask's box,
else the whole image); in-memory renders (the synthetic dataset) only keep their crops, so the
crop itself is the "full image". No intrinsics are given: COLMAP calibrates the focal, as
`relpose solve` does on photos without EXIF. The "colmap" row stays the plain pycolmap pipeline
(whole images, one camera per image, incremental mapping).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relpose_cli.data.co3d import Sequence, SequenceDataset, category_group
from relpose_cli.data.sampling import SAMPLINGS, sample_indices, sequence_seed
from relpose_cli.errors import RelposeError
from relpose_cli.eval.metrics import pair_indices, relative_rotation_errors, summarise_errors
from relpose_cli.eval.results import build_result, check_nonempty

PIPELINE_METHODS = ("sequential", "mst", "coordinate-ascent", "gradient-ascent")
METHODS = PIPELINE_METHODS + (
    "coordinate-ascent-faithful",  # coordinate ascent with the paper's settings (faithful=True)
    "regression",  # direct relative-rotation regression linked by a spanning tree
    "colmap",  # SIFT + exhaustive matching + incremental mapping (pycolmap)
    "novel-view",  # register one new view given N views with ground-truth rotations
    "hybrid",  # pycolmap's registered cameras kept, the learned energies place the rest
    "geometry-only",  # our pycolmap reconstruction alone (no network)
)
GEOMETRY_METHODS = {"hybrid": "auto", "geometry-only": "only"}  # method -> --geometry mode
DEFAULT_NS = (3, 5, 10, 20)


@dataclass
class Views:
    """What an estimator sees of one sample of N frames.

    crops: (N, S, S, 3) uint8 RGB object crops. paths: source image files (None for in-memory
    datasets). seed: per-sequence seed for stochastic solvers. known: for "novel-view" only,
    (N-1, 3, 3) ground-truth R_cam_from_world of the first N-1 views; the last view is new.
    For the geometry methods only: frames, N full images (H, W, 3) uint8; boxes (N, 4) object
    boxes (x1, y1, x2, y2) in their pixels (None = whole images).
    """

    crops: np.ndarray
    paths: list[Path] | None = None
    seed: int = 0
    known: np.ndarray | None = None
    frames: list[np.ndarray] | None = None
    boxes: np.ndarray | None = None


# views, method -> (N, 3, 3) R_cam_from_world (any gauge, except "novel-view": the gauge of known)
Estimator = Callable[[Views, str], np.ndarray]


@dataclass
class EvalConfig:
    """Settings of one evaluation run (stored in the result JSON)."""

    ns: tuple[int, ...] = DEFAULT_NS
    sampling: str = "uniform"
    methods: tuple[str, ...] = ("mst", "coordinate-ascent")
    seed: int = 0
    image_size: int = 224
    shard: tuple[int, int] = (0, 1)  # (K, M): sequences with index % M == K
    dataset: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def check(self) -> None:
        if not self.ns or any(n < 2 for n in self.ns):
            raise RelposeError(f"every N must be at least 2, got {list(self.ns)}")
        if self.sampling not in SAMPLINGS:
            raise RelposeError(f"unknown sampling {self.sampling!r}; use {' or '.join(SAMPLINGS)}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise RelposeError(
                f"unknown method {', '.join(bad) or '(none given)'}; "
                f"choose from {', '.join(METHODS)}"
            )
        k, m = self.shard
        if m < 1 or not 0 <= k < m:
            raise RelposeError(f"bad shard {k}/{m}: need 0 <= K < M")


def parse_shard(text: str | None) -> tuple[int, int]:
    """'K/M' (0-based K) -> (K, M); None -> (0, 1)."""
    if not text:
        return (0, 1)
    try:
        k, m = (int(v) for v in text.split("/"))
    except ValueError:
        raise RelposeError(f"--shard must look like K/M (e.g. 0/4), got {text!r}") from None
    if m < 1 or not 0 <= k < m:
        raise RelposeError(f"bad shard {text}: need 0 <= K < M (K is 0-based)")
    return (k, m)


def shard_sequences(seqs: list[Sequence], shard: tuple[int, int]) -> list[Sequence]:
    """The sequences of shard (K, M): every M-th one starting at K, in dataset order."""
    k, m = shard
    return [s for idx, s in enumerate(seqs) if idx % m == k]


def _frame_selection(seq: Sequence, n: int, method: str, cfg: EvalConfig) -> np.ndarray | None:
    """Frame indices for (sequence, N, method); novel-view takes N + 1 frames, the new one last."""
    key = f"{seq.category}/{seq.name}"
    if method != "novel-view":
        return sample_indices(len(seq), n, cfg.sampling, cfg.seed, key)
    idx = sample_indices(len(seq), n + 1, cfg.sampling, cfg.seed, key)
    if idx is None:
        return None
    rng = np.random.default_rng(sequence_seed(cfg.seed, key, n, "novel"))
    new = int(rng.integers(n + 1))
    return np.concatenate([np.delete(idx, new), idx[new : new + 1]])


def _errors(method: str, R_pred: np.ndarray, R_gt: np.ndarray) -> np.ndarray:
    errors = relative_rotation_errors(R_pred, R_gt)
    if method == "novel-view":  # only pairs that involve the new (last) view
        i, j = pair_indices(len(R_gt))
        new = len(R_gt) - 1
        errors = errors[(i == new) | (j == new)]
    return errors


def evaluate_sequence(
    dataset: SequenceDataset, seq: Sequence, estimator: Estimator, cfg: EvalConfig
) -> tuple[list[dict[str, Any]], list[int]]:
    """All (method, N) rows of one sequence, and the Ns it was skipped for (too few frames)."""
    rows: list[dict[str, Any]] = []
    skipped: list[int] = []
    crops: dict[int, np.ndarray] = {}
    full: dict[int, tuple[np.ndarray, np.ndarray | None, np.ndarray]] = {}
    seed = sequence_seed(cfg.seed, seq.category, seq.name) % (2**31)
    for n in cfg.ns:
        if len(seq) < n:
            skipped.append(n)
            continue
        for method in cfg.methods:
            idx = _frame_selection(seq, n, method, cfg)
            if idx is None:  # novel-view needs N + 1 frames
                continue
            need = [int(i) for i in idx if int(i) not in crops]
            if need:
                for i, c in zip(need, dataset.load_crops(seq, need, cfg.image_size), strict=True):
                    crops[i] = c
            R_gt = np.asarray(seq.R[idx], dtype=np.float64)
            views = Views(
                crops=np.stack([crops[int(i)] for i in idx]),
                paths=[Path(seq.image_paths[int(i)]) for i in idx],
                seed=seed,
                known=R_gt[:-1] if method == "novel-view" else None,
            )
            if method in GEOMETRY_METHODS:
                need = [int(i) for i in idx if int(i) not in full]
                if need:
                    frames, boxes = load_geometry_views(dataset, seq, need)
                    for k, i in enumerate(need):
                        full[i] = (frames[k], None if boxes is None else boxes[k])
                parts = [full[int(i)] for i in idx]
                views.frames = [f for f, _ in parts]
                has_box = all(b is not None for _, b in parts)
                views.boxes = np.stack([b for _, b in parts]) if has_box else None
            start = time.perf_counter()
            R_pred = np.asarray(estimator(views, method), dtype=np.float64)
            seconds = time.perf_counter() - start
            if R_pred.shape != R_gt.shape:
                raise RelposeError(
                    f"method {method} returned rotations of shape {R_pred.shape}, "
                    f"expected {R_gt.shape}"
                )
            row = {
                "dataset": cfg.dataset,
                "category": seq.category,
                "group": seq.group or category_group(seq.category),
                "sequence": seq.name,
                "method": method,
                "n": n,
                "sampling": cfg.sampling,
                "frames": [int(i) for i in idx],
                **summarise_errors(_errors(method, R_pred, R_gt)),
                "seconds": seconds,
            }
            rows.append(row)
    return rows, skipped


def _file_frame(seq: Sequence, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Full photo (H, W, 3) and the square box of its network crop (4,) of frame i.

    Box priority as in `relpose_cli.data.co3d.crop_frame`: seq.boxes, the mask, the whole image.
    """
    from relpose_cli.data.co3d import frame_image_and_box
    from relpose_cli.data.images import check_box, square_box, whole_image_box

    image, box = frame_image_and_box(seq, i)
    h, w = image.shape[:2]
    path = str(seq.image_paths[i])
    sq = whole_image_box(w, h) if box is None else square_box(check_box(box, w, h, path))
    return image, np.asarray(sq, dtype=np.float64)


def load_geometry_views(
    dataset: SequenceDataset, seq: Sequence, indices: list[int]
) -> tuple[list[np.ndarray], np.ndarray | None]:
    """Full frames and object boxes (k, 4) or None of frames `indices`.

    A dataset may provide its own `load_frames(seq, indices)` (the in-memory renders do);
    otherwise the frames are read from seq.image_paths (see the module docstring).
    """
    own = getattr(dataset, "load_frames", None)
    if own is not None:
        return own(seq, indices)
    parts = [_file_frame(seq, int(i)) for i in indices]
    return [p[0] for p in parts], np.stack([p[1] for p in parts])


def run_evaluation(
    dataset: SequenceDataset,
    estimator: Estimator,
    cfg: EvalConfig,
    on_sequence: Callable[[Sequence], None] | None = None,
) -> dict[str, Any]:
    """Evaluate the sequences of shard cfg.shard -> a result dict (see `build_result`).

    Raises RelposeError when nothing at all could be evaluated in an unsharded run (e.g. every
    sequence is shorter than every N); in a shard an empty result is allowed (merge checks).
    """
    cfg.check()
    seqs = dataset.sequences()
    if not seqs:
        raise RelposeError(f"dataset {cfg.dataset or dataset.name} has no sequences")
    mine = shard_sequences(seqs, cfg.shard)
    rows: list[dict[str, Any]] = []
    skipped: dict[int, int] = defaultdict(int)
    for seq in mine:
        seq_rows, seq_skipped = evaluate_sequence(dataset, seq, estimator, cfg)
        rows.extend(seq_rows)
        for n in seq_skipped:
            skipped[n] += 1
        if on_sequence is not None:
            on_sequence(seq)
    result = build_result(rows, cfg, {str(n): skipped.get(n, 0) for n in cfg.ns}, len(mine))
    if cfg.shard[1] == 1:
        check_nonempty(result, longest=max(len(s) for s in seqs))
    return result
