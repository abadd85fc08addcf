"""Frame sampling: uniform formula, seeded random draws, skipping short sequences."""

import numpy as np
import pytest

from relpose_cli.data.sampling import random_indices, sample_indices, uniform_indices
from relpose_cli.errors import RelposeError


def test_uniform_is_floor_of_linspace():
    assert uniform_indices(10, 3).tolist() == [0, 3, 6]
    assert uniform_indices(100, 5).tolist() == [0, 19, 39, 59, 79]
    for n_frames in range(21, 60):
        idx = uniform_indices(n_frames, 20)
        ref = np.floor(np.linspace(0, n_frames - 1, 20, endpoint=False)).astype(int)
        assert idx.tolist() == ref.tolist()
        assert len(np.unique(idx)) == 20


def test_uniform_with_exactly_n_frames_takes_all():
    assert uniform_indices(5, 5).tolist() == [0, 1, 2, 3, 4]


def test_random_is_seeded_sorted_distinct():
    a = random_indices(50, 10, seed=3)
    assert a.tolist() == sorted(a.tolist()) and len(set(a.tolist())) == 10
    assert a.tolist() == random_indices(50, 10, seed=3).tolist()
    x = sample_indices(50, 10, "random", seed=0, key="seqA")
    y = sample_indices(50, 10, "random", seed=0, key="seqB")
    assert x.tolist() == sample_indices(50, 10, "random", seed=0, key="seqA").tolist()
    assert x.tolist() != y.tolist()


def test_short_sequences_are_skipped_and_bad_input_rejected():
    assert sample_indices(4, 5, "uniform") is None
    assert sample_indices(4, 5, "random") is None
    with pytest.raises(RelposeError, match="unknown sampling"):
        sample_indices(10, 3, "stratified")
    with pytest.raises(RelposeError):
        sample_indices(10, 0, "uniform")
