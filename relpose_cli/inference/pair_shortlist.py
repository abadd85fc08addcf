"""Which photo pairs the engine matches in full: all of them for a few photos, a shortlist for many.

Exhaustive SIFT matching and verification of 20 photos (190 pairs, ~8,000 features each) is
most of a reconstruction's time, and on object-centred captures most pairs do not verify. Each
pair is therefore first ranked by a cheap count: mutual nearest neighbours that pass Lowe's
ratio test among the SHORTLIST_FEATURES largest-scale SIFT features of its two photos. The best
`share` of all pairs, plus each photo's `per_image` best partners (so no photo is left without
a chance), are matched in full; docs/experiments.md records what that keeps and costs.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

import numpy as np

EXHAUSTIVE_UP_TO = 10  # photos: at or below, every pair is matched
SHORTLIST_FEATURES = 1024
SHORTLIST_SHARE = 0.25
SHORTLIST_PER_IMAGE = 2
MAX_RATIO = 0.8  # COLMAP's SIFT matching ratio test (on descriptor angles)


def largest_features(keypoints: np.ndarray, descriptors: np.ndarray,
                     count: int = SHORTLIST_FEATURES) -> np.ndarray:
    """The unit (k, 128) float32 descriptors of the `count` largest-scale keypoints.

    keypoints: COLMAP's (n, 6) rows x, y, a11, a12, a21, a22, whose affine determinant is the
    squared scale; descriptors: the matching (n, 128) rows."""
    scale = np.abs(keypoints[:, 2] * keypoints[:, 5] - keypoints[:, 3] * keypoints[:, 4])
    top = np.argsort(-scale, kind="stable")[:count]
    d = np.asarray(descriptors, np.float32)[top]
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def match_counts(descriptors: Sequence[np.ndarray]) -> np.ndarray:
    """(N, N) symmetric counts of mutual nearest neighbours passing the ratio test between
    every two photos' unit descriptors (diagonal 0). A feature tied with another for its
    nearest neighbour's best similarity counts as mutual too (COLMAP's uint8 descriptors
    repeat now and then: on 20 gold_cape photos that moved 4 of 190 pair counts, not the
    shortlist)."""
    n = len(descriptors)
    counts = np.zeros((n, n), np.int64)
    for a in range(n):
        for b in range(a + 1, n):
            da, db = descriptors[a], descriptors[b]
            if len(da) < 2 or len(db) < 2:
                continue
            sim = da @ db.T
            rows = np.arange(len(da))
            best_b = sim.argmax(1)
            first = sim[rows, best_b]
            # mutual: the row's best is its column's best too (numpy's column max is ~40x faster
            # than its column argmax on these 1024 x 1024 blocks: 0.5 s for 190 pairs, not 2 s)
            mutual = first >= sim.max(0)[best_b]
            sim[rows, best_b] = -np.inf
            angles = np.arccos(np.clip(np.stack([first, sim.max(1)]), -1.0, 1.0))
            ok = mutual & (angles[0] < MAX_RATIO * angles[1])
            counts[a, b] = counts[b, a] = int(ok.sum())
    return counts


def shortlist(counts: np.ndarray, share: float = SHORTLIST_SHARE,
              per_image: int = SHORTLIST_PER_IMAGE) -> list[tuple[int, int]]:
    """Pairs (a < b) to match: the best `share` of all pairs by count, plus every photo's
    `per_image` best partners; all pairs when there are at most EXHAUSTIVE_UP_TO photos.
    Ties break by index, so the choice is deterministic."""
    n = counts.shape[0]
    pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
    if n <= EXHAUSTIVE_UP_TO:
        return pairs
    ranked = sorted(pairs, key=lambda p: -counts[p])
    keep = set(ranked[:int(np.ceil(share * len(pairs)))])
    for a in range(n):
        partners = sorted((b for b in range(n) if b != a), key=lambda b: -counts[a, b])
        keep.update((min(a, b), max(a, b)) for b in partners[:per_image])
    return sorted(keep)


def choose_pairs(pycolmap: ModuleType, database: Path, names: Sequence[str]
                 ) -> list[tuple[str, str]] | None:
    """The photo-name pairs of a database with extracted features to match in full, or None
    (match exhaustively) for at most EXHAUSTIVE_UP_TO photos."""
    if len(names) <= EXHAUSTIVE_UP_TO:
        return None
    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        descriptors = [largest_features(db.read_keypoints(ids[name]),
                                        np.asarray(db.read_descriptors(ids[name]).data))
                       for name in names]
    finally:
        db.close()
    return [(names[a], names[b]) for a, b in shortlist(match_counts(descriptors))]
