"""Choosing the photo pairs to match in full (`inference/pair_shortlist.py`)."""

import numpy as np
import pytest

from relpose_cli.inference import pair_shortlist as sl


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def test_largest_features_keeps_the_largest_scales_normalised():
    rng = np.random.default_rng(0)
    scales = np.array([1.0, 5.0, 2.0, 4.0, 3.0])
    keypoints = np.zeros((5, 6))
    keypoints[:, 2] = keypoints[:, 5] = scales  # a11 = a22 = scale: det = scale^2
    descriptors = rng.integers(0, 255, (5, 128)).astype(np.uint8)
    top = sl.largest_features(keypoints, descriptors, count=3)
    expected = _unit(descriptors[[1, 3, 4]].astype(np.float64))
    np.testing.assert_allclose(top, expected, rtol=1e-5)


def test_match_counts_see_shared_features_and_not_unrelated_ones():
    rng = np.random.default_rng(1)
    base = _unit(rng.random((200, 128)) ** 4)
    same = _unit(base + 0.01 * rng.random(base.shape))  # the same 200 features, a little noisy
    other = _unit(rng.random((200, 128)) ** 4)
    counts = sl.match_counts([base, same, other])
    assert counts[0, 1] == counts[1, 0] >= 190
    assert counts[0, 2] < 20 and counts[1, 2] < 20
    assert np.all(np.diag(counts) == 0)


def test_few_photos_match_every_pair():
    counts = np.random.default_rng(2).integers(0, 50, (10, 10))
    assert len(sl.shortlist(counts + counts.T)) == 45


def test_shortlist_keeps_the_best_share_and_each_photos_best_partners():
    n = 20
    rng = np.random.default_rng(3)
    counts = rng.integers(0, 30, (n, n))
    counts = np.triu(counts, 1) + np.triu(counts, 1).T
    counts[7, :] = counts[:, 7] = 0  # a photo that matches nothing well
    counts[7, 12] = counts[12, 7] = 1
    pairs = sl.shortlist(counts, share=0.25, per_image=2)
    all_pairs = n * (n - 1) // 2
    best = sorted(((a, b) for a in range(n) for b in range(a + 1, n)),
                  key=lambda p: -counts[p])[:int(np.ceil(0.25 * all_pairs))]
    assert set(best) <= set(pairs)
    assert len(pairs) < all_pairs
    assert (7, 12) in pairs  # its best partner, though far below the cut
    for a in range(n):
        assert sum(a in p for p in pairs) >= 2
    assert pairs == sorted(set(pairs)) and all(a < b for a, b in pairs)
    assert pairs == sl.shortlist(counts, share=0.25, per_image=2)  # deterministic


@pytest.mark.parametrize("n", [3, 10])
def test_choose_pairs_is_exhaustive_for_few_photos(n):
    class NoDatabase:  # choose_pairs must not even open the database
        class Database:
            @staticmethod
            def open(_):
                raise AssertionError("opened")

    assert sl.choose_pairs(NoDatabase, None, [f"{k}.png" for k in range(n)]) is None
