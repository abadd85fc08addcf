"""Batch evaluation: sample N frames per sequence, run every method, score every ordered pair.

The protocol of the paper (Sec. 4.1): for N in {3, 5, 10, 20} frames per sequence (uniform or
random sampling), the error of every ordered pair's relative rotation; Acc@15 / Acc@30 per
sequence, averaged per category, then the unweighted mean over categories (seen / unseen).
Also "novel-view" registration: N views with ground-truth cameras plus one new view to place.

The estimator is a parameter (`Estimator`: views + method name -> rotations), so the protocol is
tested with fakes and the same code runs the network, the regression baseline and COLMAP.
Results are plain dicts (JSON-ready): per-sequence `rows`, per-category and summary tables
recomputed from the rows, so shards merge by concatenating rows (`merge_results`).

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

import math
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from relpose_cli.data.co3d import Sequence, SequenceDataset, category_group
from relpose_cli.data.sampling import SAMPLINGS, sample_indices, sequence_seed
from relpose_cli.errors import RelposeError
from relpose_cli.eval.metrics import pair_indices, relative_rotation_errors, summarise_errors
from relpose_cli.log import logger

RESULT_FORMAT = "relpose.eval/1"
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
    boxes (x1, y1, x2, y2) in their pixels (None = whole images). intrinsics: (N, 3, 3) of the
    crops where the dataset knows them (the dense votes need them).
    """

    crops: np.ndarray
    paths: list[Path] | None = None
    seed: int = 0
    known: np.ndarray | None = None
    frames: list[np.ndarray] | None = None
    boxes: np.ndarray | None = None
    intrinsics: np.ndarray | None = None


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
            if hasattr(dataset, "crop_intrinsics"):
                views.intrinsics = dataset.crop_intrinsics(seq, idx, cfg.image_size)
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


def check_nonempty(result: dict[str, Any], longest: int | None = None) -> None:
    """RelposeError if a (complete) result has no rows, saying why."""
    if result["rows"]:
        return
    ns = result["config"]["ns"]
    extra = f"; the longest sequence has {longest} frames" if longest is not None else ""
    raise RelposeError(
        f"nothing evaluated: every sequence has fewer frames than every N in {ns}{extra}"
    )


def _mean(values: Iterable[float]) -> float:
    vals = [v for v in values if not math.isnan(v)]
    return float(np.mean(vals)) if vals else float("nan")


METRIC_KEYS = ("acc15", "acc30", "auc30")


def summarise(rows: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """Rows -> (per_category, summary) tables.

    per_category: mean over a category's sequences, per (method, N). summary: per (method, N)
    and group ('seen', 'unseen', 'other', and 'all'), the unweighted mean over categories.
    """
    by_cat: dict[tuple[str, int, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        by_cat[(r["method"], r["n"], r["category"])].append(r)
    per_category = []
    for (method, n, cat), rs in sorted(by_cat.items()):
        entry = {"method": method, "n": n, "category": cat, "group": rs[0]["group"]}
        entry.update({k: _mean(r[k] for r in rs) for k in METRIC_KEYS})
        entry["sequences"] = len(rs)
        per_category.append(entry)
    groups: dict[tuple[str, int, str], list[dict[str, Any]]] = defaultdict(list)
    for c in per_category:
        groups[(c["method"], c["n"], c["group"])].append(c)
        groups[(c["method"], c["n"], "all")].append(c)
    summary = []
    for (method, n, group), cs in sorted(groups.items()):
        entry = {"method": method, "n": n, "group": group}
        entry.update({k: _mean(c[k] for c in cs) for k in METRIC_KEYS})
        entry["categories"] = len(cs)
        entry["sequences"] = sum(c["sequences"] for c in cs)
        summary.append(entry)
    return per_category, summary


def _row_key(r: dict[str, Any]) -> tuple[str, int, str, str]:
    return (r["method"], r["n"], r["category"], r["sequence"])


def build_result(
    rows: list[dict[str, Any]], cfg: EvalConfig | dict[str, Any], skipped: dict[str, int],
    sequences: int,
) -> dict[str, Any]:
    """Assemble the JSON result: config, counts, sorted rows and the tables derived from them."""
    rows = sorted(rows, key=_row_key)
    per_category, summary = summarise(rows)
    config = asdict(cfg) if isinstance(cfg, EvalConfig) else dict(cfg)
    config["ns"] = list(config["ns"])
    config["methods"] = list(config["methods"])
    config["shard"] = list(config["shard"])
    return {
        "format": RESULT_FORMAT,
        "config": config,
        "sequences": sequences,
        "skipped_too_short": skipped,
        "summary": summary,
        "per_category": per_category,
        "rows": rows,
    }


_MERGE_MUST_MATCH = ("ns", "sampling", "methods", "seed", "image_size", "dataset", "extra")


def merge_results(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Combine shard results (same settings, disjoint sequences) into one result.

    Raises RelposeError if the settings differ, a shard is missing or repeated, or a sequence
    appears in two inputs.
    """
    if not results:
        raise RelposeError("nothing to merge")
    for r in results:
        if r.get("format") != RESULT_FORMAT:
            raise RelposeError(f"not a relpose eval result (format {r.get('format')!r})")
    base = results[0]["config"]
    for r in results[1:]:
        for key in _MERGE_MUST_MATCH:
            if r["config"].get(key) != base.get(key):
                raise RelposeError(
                    f"cannot merge results with different '{key}': "
                    f"{base.get(key)!r} vs {r['config'].get(key)!r}"
                )
    shards = sorted(tuple(r["config"]["shard"]) for r in results)
    m = shards[0][1]
    if any(s[1] != m for s in shards) or len(set(shards)) != len(shards):
        raise RelposeError(f"inconsistent shards: {', '.join(f'{k}/{mm}' for k, mm in shards)}")
    if len(shards) != m:
        have = {k for k, _ in shards}
        lost = [f"{k}/{m}" for k in range(m) if k not in have]
        raise RelposeError(f"missing shard(s) {', '.join(lost)}")
    rows: list[dict[str, Any]] = []
    seen: set[tuple[str, int, str, str]] = set()
    for r in results:
        for row in r["rows"]:
            key = _row_key(row)
            if key in seen:
                raise RelposeError(f"sequence {row['category']}/{row['sequence']} in two inputs")
            seen.add(key)
            rows.append(row)
    skipped = {
        n: sum(int(r["skipped_too_short"].get(n, 0)) for r in results)
        for n in results[0]["skipped_too_short"]
    }
    config = dict(base, shard=[0, 1])
    merged = build_result(rows, config, skipped, sum(int(r["sequences"]) for r in results))
    check_nonempty(merged)
    logger.info("merged %d shards: %d rows", len(results), len(rows))
    return merged


# ---------------------------------------------------------------------------------------------
# Estimators backed by the network, the regression baseline and COLMAP


def reconstruct_frames(frames: list[np.ndarray], boxes: np.ndarray | None, seed: int = 0):
    """`colmap_engine.reconstruct` of in-memory frames (written as PNGs to a temporary folder),
    keypoints where `relpose solve` takes them: inside the boxes only when the background
    stands still (`folder.keypoint_region`)."""
    import tempfile

    from PIL import Image

    from relpose_cli.data.background import still_background
    from relpose_cli.inference.colmap_engine import reconstruct

    with tempfile.TemporaryDirectory(prefix="relpose-eval-") as tmp:
        paths = []
        for k, frame in enumerate(frames):
            paths.append(Path(tmp) / f"{k:03d}.png")
            Image.fromarray(frame).save(paths[-1])
        sizes = [(f.shape[1], f.shape[0]) for f in frames]
        if boxes is not None and not still_background(paths, sizes, list(boxes)):
            boxes = None
        return reconstruct(paths, sizes, None if boxes is None else list(boxes), seed=seed)


def model_estimator(
    model: Any | None,
    regression: Any | None = None,
    iterations: int | None = None,
    samples: int | None = None,
    register_samples: int = 2000,
    votes: bool = False,
) -> Estimator:
    """An Estimator running RelPose solvers (`model`), the regression baseline and COLMAP.

    model: a RelPoseModel (needed for the pipeline methods, novel-view and hybrid); regression: a
    RegressionModel (needed for "regression"). iterations / samples: solver overrides (None =
    the pipeline's defaults; the "-faithful" method uses the paper's settings). "hybrid" and
    "geometry-only" are `relpose solve --geometry auto` / `only` on Views.frames / boxes (the
    reconstruction inside the timed call). votes: add the dense-vote term to the learned
    methods (needs Views.intrinsics; `relpose solve --votes`).
    """
    import torch

    from relpose_cli.data.images import to_tensor

    def dense(views: Views, images):
        if not votes:
            return None
        from relpose_cli.inference.pipeline import dense_votes_for

        K = needs(views.intrinsics, "--votes",
                  "the crops' intrinsics, which only --dataset synthetic gives")
        return dense_votes_for(images, K)

    def needs(obj: Any, method: str, what: str) -> Any:
        if obj is None:
            raise RelposeError(f"method {method} needs {what}")
        return obj

    def estimate(views: Views, method: str) -> np.ndarray:
        if method == "colmap":
            from relpose_cli.eval.colmap_baseline import colmap_rotations

            return colmap_rotations(views.crops, views.paths, views.seed)[0]
        if method == "regression":
            from relpose_cli.model.regression import regression_rotations

            reg = needs(regression, method, "--regression-weights")
            return regression_rotations(reg, to_tensor(list(views.crops))).numpy()
        images = to_tensor(list(views.crops))
        if method in GEOMETRY_METHODS:
            from relpose_cli.inference.pipeline import (
                colmap_hybrid_rotations,
                colmap_only_rotations,
            )

            frames = needs(views.frames, method, "full frames (Views.frames)")
            recon = reconstruct_frames(frames, views.boxes, views.seed)
            if GEOMETRY_METHODS[method] == "only":
                return colmap_only_rotations(recon, len(frames)).rotations.numpy()
            net = needs(model, method, "a RelPose model (--weights)")
            with torch.no_grad():
                res = colmap_hybrid_rotations(net, images, recon, seed=views.seed,
                                              iterations=iterations, samples=samples,
                                              votes=dense(views, images))
            return res.rotations.detach().double().numpy()
        net = needs(model, method, "a RelPose model (--weights)")
        if method == "novel-view":
            from relpose_cli.inference.pipeline import register_rotations

            known = needs(views.known, method, "known rotations")
            fixed = {k: torch.as_tensor(R) for k, R in enumerate(known)}
            with torch.no_grad():
                res = register_rotations(net, images, fixed, seed=views.seed,
                                         samples=register_samples, votes=dense(views, images))
            return res.rotations.detach().double().numpy()
        from relpose_cli.inference.pipeline import estimate_rotations

        faithful = method.endswith("-faithful")
        base = method.removesuffix("-faithful")
        with torch.no_grad():
            res = estimate_rotations(
                net, images, method=base, seed=views.seed, iterations=iterations,
                samples=samples, faithful=faithful, votes=dense(views, images),
            )
        return res.rotations.detach().double().numpy()

    return estimate


# ---------------------------------------------------------------------------------------------
# Datasets other than CO3D, adapted to SequenceDataset


class FolderDataset:
    """Photo sets with `cameras_gt.json` (DESIGN.md): DIR itself, or every sub-folder that has one.

    Each photo set is one sequence; its category is the folder name (group 'other' unless it is a
    CO3D category name). Boxes come from bboxes.json / masks/ like `relpose solve`; without
    either, `box` = "auto" estimates them (rows of NaN in seq.boxes: the whole image) or "whole".
    """

    name = "folder"

    def __init__(self, root: str | Path, box: str = "whole") -> None:
        from relpose_cli.data.folder import GT_FILE, load_photo_set

        root = Path(root)
        if not root.is_dir():
            raise RelposeError(f"folder not found: {root}")
        dirs = [root] if (root / GT_FILE).is_file() else sorted(
            p for p in root.iterdir() if (p / GT_FILE).is_file()
        )
        if not dirs:
            raise RelposeError(f"no {GT_FILE} in {root} or its sub-folders")
        self._seqs: list[Sequence] = []
        for d in dirs:
            ps = load_photo_set(d, box=box)
            gt = ps.gt or {}
            keep = [k for k, n in enumerate(ps.names) if n in gt]
            if len(keep) < 2:
                raise RelposeError(f"{d / GT_FILE}: fewer than 2 images have a camera")
            cams = [gt[ps.names[k]] for k in keep]
            self._seqs.append(
                Sequence(
                    name=d.name,
                    category=d.name,
                    image_paths=[ps.paths[k] for k in keep],
                    R=np.stack([c.R for c in cams]),
                    t=np.stack([c.t for c in cams]),
                    K=np.stack([c.K for c in cams]),
                    sizes=np.array([ps.sizes[k] for k in keep], dtype=np.int64),
                    boxes=None if ps.boxes is None else np.array(
                        [ps.boxes[k] or (np.nan,) * 4 for k in keep], dtype=np.float64),
                )
            )

    def sequences(self) -> list[Sequence]:
        return list(self._seqs)

    def load_crops(self, seq: Sequence, indices: Any, size: int) -> np.ndarray:
        from relpose_cli.data.co3d import crop_frame

        return np.stack([crop_frame(seq, int(i), size) for i in indices])


class InMemoryDataset:
    """Sequences whose frames are already images in memory (e.g. synthetic renders).

    images[name]: (V, S0, S0, 3) uint8 object-centred renders; crops are these, resized.
    """

    def __init__(self, name: str, seqs: list[Sequence], images: dict[str, np.ndarray]) -> None:
        self.name, self._seqs, self._images = name, seqs, images

    def sequences(self) -> list[Sequence]:
        return list(self._seqs)

    def load_frames(self, seq: Sequence, indices: Any) -> tuple[list[np.ndarray], None]:
        """The stored renders as full frames (no box: the whole render); only crops are kept,
        so a frame is its crop."""
        imgs = self._images[f"{seq.category}/{seq.name}"][list(indices)]
        return list(imgs), None

    def crop_intrinsics(self, seq: Sequence, indices: Any, size: int) -> np.ndarray:
        """(k, 3, 3) intrinsics of the crops `load_crops` gives (seq.K is the renders')."""
        idx = np.asarray(indices, dtype=np.int64)
        K = np.asarray(seq.K, dtype=np.float64)[idx].copy()
        K[:, :2] *= (size / np.asarray(seq.sizes, dtype=np.float64)[idx, 0])[:, None, None]
        return K

    def load_crops(self, seq: Sequence, indices: Any, size: int) -> np.ndarray:
        from PIL import Image

        imgs = self._images[f"{seq.category}/{seq.name}"][list(indices)]
        if imgs.shape[1] == size:
            return imgs
        return np.stack([
            np.asarray(Image.fromarray(im).resize((size, size), Image.Resampling.BICUBIC))
            for im in imgs
        ])


def _round_robin(specs: list[Any], count: int) -> list[Any]:
    """Up to `count` specs taken one category at a time (instance 0 of each, then 1, ...)."""
    by_cat: dict[str, list[Any]] = defaultdict(list)
    for sp in specs:
        by_cat[sp.category].append(sp)
    out: list[Any] = []
    depth = 0
    while len(out) < count and any(depth < len(v) for v in by_cat.values()):
        for cat in sorted(by_cat):
            if depth < len(by_cat[cat]) and len(out) < count:
                out.append(by_cat[cat][depth])
        depth += 1
    return out


def synthetic_dataset(
    n_objects: int = 8, n_views: int = 20, image_size: int = 224, seed: int = 0,
    categories: list[str] | None = None,
) -> InMemoryDataset:
    """Held-out rendered objects with exact cameras, generated reproducibly.

    Objects come from relpose_cli.synthetic.objects.list_objects(): `n_objects` held-out instances
    of training categories (group "seen") and `n_objects` objects of held-out categories (group
    "unseen"), taken round-robin over categories; `categories` filters by category name. Each
    object gets `n_views` turntable-band views rendered with a generator seeded from `seed` and
    the object's name, so every run (and shard) sees the same images.
    """
    from relpose_cli.synthetic import sequences as synthetic
    from relpose_cli.synthetic.objects import list_objects

    if not synthetic.photo_background_count():
        logger.warning("no background photos in %s: the renders use plain, gradient and noise "
                       "backgrounds only, so scores differ from runs on a machine that has them",
                       " or ".join(synthetic.PHOTO_DIRS))
    splits = list_objects()
    chosen: list[tuple[str, Any]] = []
    for key, group in (("test", "seen"), ("test_categories", "unseen")):
        specs = [sp for sp in splits[key] if not categories or sp.category in categories]
        chosen += [(group, sp) for sp in _round_robin(specs, n_objects)]
    if not chosen:
        known = sorted({sp.category for v in splits.values() for sp in v})
        raise RelposeError(
            f"no synthetic test objects in categories {', '.join(categories or [])} "
            f"(available: {', '.join(known)})"
        )
    seqs, images = [], {}
    for group, spec in chosen:
        rng = np.random.default_rng(sequence_seed(seed, "synthetic", spec.name))
        imgs, R, boxes, cams = synthetic.render_views(
            spec, n_views, rng, image_size=image_size, mode="band", return_boxes=True
        )
        name = spec.name.replace("/", "_")
        images[f"{spec.category}/{name}"] = np.asarray(imgs)
        v = len(R)
        seqs.append(Sequence(
            name=name, category=spec.category, group=group,
            image_paths=[Path(f"{spec.category}/{name}/{i:03d}.png") for i in range(v)],
            R=np.asarray(R, dtype=np.float64), t=np.tile([0.0, 0.0, 1.0], (v, 1)),
            K=np.stack([synthetic.crop_intrinsics(c.K, b, image_size) for c, b in zip(cams, boxes,
                                                                            strict=True)]),
            sizes=np.full((v, 2), image_size, dtype=np.int64),
        ))
    return InMemoryDataset("synthetic", seqs, images)


# ---------------------------------------------------------------------------------------------
# Reports: markdown, CSV, plot


def _pct(v: float) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def summary_grid(result: dict[str, Any]) -> tuple[list[int], list[tuple[str, str]],
                                                   dict[tuple[str, str, int], dict]]:
    """(Ns, [(method, group)] rows, {(method, group, N): summary entry}) for table layouts."""
    cells = {(s["method"], s["group"], s["n"]): s for s in result["summary"]}
    ns = sorted({s["n"] for s in result["summary"]})
    order = {m: k for k, m in enumerate(result["config"]["methods"])}
    gorder = {"seen": 0, "unseen": 1, "other": 2, "all": 3}
    keys = sorted({(m, g) for m, g, _ in cells}, key=lambda x: (order.get(x[0], 99),
                                                                 gorder.get(x[1], 9)))
    # "all" equals the single group when only one group is present: drop the duplicate.
    groups = {g for _, g in keys if g != "all"}
    if len(groups) == 1:
        keys = [k for k in keys if k[1] != "all"]
    return ns, keys, cells


def markdown_report(result: dict[str, Any]) -> str:
    """Summary (method × group rows, N columns of Acc@15 / Acc@30 in %) and per-category tables."""
    ns, keys, cells = summary_grid(result)
    cfg = result["config"]
    lines = [f"### Rotation accuracy ({cfg['dataset']}, {cfg['sampling']} sampling), "
             "Acc@15 / Acc@30 (%)", ""]
    lines.append("| method | categories | " + " | ".join(f"N={n}" for n in ns) + " |")
    lines.append("|---|---|" + "---|" * len(ns))
    for m, g in keys:
        vals = [cells.get((m, g, n)) for n in ns]
        txt = [f"{_pct(c['acc15'])} / {_pct(c['acc30'])}" if c else "—" for c in vals]
        lines.append(f"| {m} | {g} | " + " | ".join(txt) + " |")
    lines += ["", "### Per category, Acc@15 / Acc@30 (%)", ""]
    methods = cfg["methods"]
    per = {(c["method"], c["category"], c["n"]): c for c in result["per_category"]}
    cats = sorted({c["category"] for c in result["per_category"]})
    cols = [(m, n) for m in methods for n in ns]
    lines.append("| category | " + " | ".join(f"{m} N={n}" for m, n in cols) + " |")
    lines.append("|---|" + "---|" * len(cols))
    for cat in cats:
        txt = []
        for m, n in cols:
            c = per.get((m, cat, n))
            txt.append(f"{_pct(c['acc15'])} / {_pct(c['acc30'])}" if c else "—")
        lines.append(f"| {cat} | " + " | ".join(txt) + " |")
    skipped = {n: v for n, v in result["skipped_too_short"].items() if v}
    if skipped:
        lines += ["", "Skipped (fewer than N frames): "
                  + ", ".join(f"N={n}: {v}" for n, v in skipped.items())]
    return "\n".join(lines) + "\n"


CSV_FIELDS = ("dataset", "category", "group", "sequence", "method", "n", "sampling", "acc15",
              "acc30", "auc30", "mean_error", "median_error", "seconds", "frames")


def csv_report(result: dict[str, Any]) -> str:
    """Per-sequence rows as CSV (frames joined with spaces)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in result["rows"]:
        w.writerow({**r, "frames": " ".join(map(str, r["frames"]))})
    return buf.getvalue()


def plot_accuracy(result: dict[str, Any], path: str | Path) -> Path:
    """Accuracy vs N per method (Acc@15 and Acc@30 panels; seen solid, unseen dashed) -> PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from relpose_cli.io import atomic_path

    ns, keys, cells = summary_grid(result)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    styles = {"seen": "-", "unseen": "--", "other": "-", "all": ":"}
    for ax, metric, title in zip(axes, ("acc15", "acc30"), ("Acc@15", "Acc@30"), strict=True):
        for k, (m, g) in enumerate(keys):
            xs = [n for n in ns if (m, g, n) in cells]
            ys = [100 * cells[(m, g, n)][metric] for n in xs]
            ax.plot(xs, ys, styles.get(g, "-"), marker="o", color=f"C{k % 10}",
                    label=f"{m} ({g})")
        ax.set_xticks(ns)
        ax.set_xlabel("N (images)")
        ax.set_title(title)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("accuracy (%)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return path
