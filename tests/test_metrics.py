"""Rotation metrics against hand-computed cases and scipy."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from relpose_cli.eval.metrics import (
    accuracy,
    accuracy_row,
    auc,
    baseline_bands,
    pair_indices,
    relative_rotation_errors,
    rotation_errors,
    summarise_errors,
)


def _rand(n: int, seed: int) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()


def test_pairs_are_ordered_and_complete():
    i, j = pair_indices(4)
    assert len(i) == 12 and np.all(i != j)
    assert len(set(zip(i.tolist(), j.tolist(), strict=True))) == 12


def test_perfect_prediction_and_global_rotation_is_free():
    R = _rand(6, 0)
    G = _rand(1, 1)[0]
    errors = relative_rotation_errors(R @ G, R)  # same cameras, different world frame
    assert errors.shape == (30,)
    assert np.allclose(errors, 0.0, atol=1e-5)
    assert accuracy(errors, 15) == 1.0


@pytest.mark.parametrize("n", [3, 5, 10, 20])
def test_one_camera_off_by_40_degrees(n):
    R = _rand(n, n)
    off = Rotation.from_rotvec(np.radians(40) * np.array([0.0, 0.6, 0.8])).as_matrix()
    pred = R.copy()
    pred[1] = off @ R[1]
    G = _rand(1, 7)[0]
    errors = relative_rotation_errors(pred @ G, R)
    expected = 1 - 2 * (n - 1) / (n * (n - 1))
    assert accuracy(errors, 30) == pytest.approx(expected)
    assert accuracy(errors, 45) == 1.0
    bad = errors[errors > 1]
    assert len(bad) == 2 * (n - 1) and np.allclose(bad, 40.0, atol=1e-4)


def test_errors_match_scipy():
    Rp, Rg = _rand(5, 3), _rand(5, 4)
    i, j = pair_indices(5)
    ref = []
    for a, b in zip(i, j, strict=True):
        rel_p = Rotation.from_matrix(Rp[b] @ Rp[a].T)
        rel_g = Rotation.from_matrix(Rg[b] @ Rg[a].T)
        ref.append(np.degrees((rel_p.inv() * rel_g).magnitude()))
    assert np.allclose(relative_rotation_errors(Rp, Rg), ref, atol=1e-6)
    assert np.allclose(rotation_errors(Rp, Rg),
                       np.degrees((Rotation.from_matrix(Rp).inv()
                                   * Rotation.from_matrix(Rg)).magnitude()), atol=1e-6)


def test_accepts_torch_and_checks_shapes():
    R = torch.eye(3).repeat(3, 1, 1)
    assert relative_rotation_errors(R, R).shape == (6,)
    with pytest.raises(ValueError):
        relative_rotation_errors(np.eye(3)[None].repeat(3, 0), np.eye(3)[None].repeat(4, 0))


def test_accuracy_and_auc_by_hand():
    e = np.array([0.0, 10.0, 15.0, 29.9, 30.0, 60.0])
    assert accuracy(e, 15) == pytest.approx(2 / 6)  # strictly below the threshold
    assert accuracy(e, 30) == pytest.approx(4 / 6)
    # AUC on [0, 30]: mean of max(0, 1 - e/30)
    assert auc(np.array([0.0, 15.0, 30.0, 60.0])) == pytest.approx(0.375)
    grid = np.linspace(0, 30, 30001)
    e2 = np.array([3.0, 7.5, 22.0, 40.0])
    numeric = np.trapezoid([accuracy(e2, t) for t in grid], grid) / 30
    assert auc(e2) == pytest.approx(numeric, abs=1e-3)
    assert math.isnan(accuracy(np.array([]), 15)) and math.isnan(auc(np.array([])))
    s = summarise_errors(e)
    assert {"acc15", "acc30", "auc30", "mean_error", "median_error"} <= set(s)


def test_baseline_bands_split_every_angle_once_and_keep_half_turns():
    bands = baseline_bands([0.0, 44.9, 45.0, 90.0, 179.0, 180.0])
    assert [label for label, _ in bands] == ["0-45°", "45-90°", "90-180°"]
    assert [m.tolist() for _, m in bands] == [
        [True, True, False, False, False, False],
        [False, False, True, False, False, False],
        [False, False, False, True, True, True],
    ]


def test_accuracy_row_is_overall_then_per_band_with_nan_for_an_empty_band():
    errors = [10.0, 20.0, 40.0, 14.0]
    baselines = [10.0, 30.0, 100.0, 120.0]  # two pairs 0-45°, none 45-90°, two 90-180°
    row = accuracy_row(errors, baselines)
    assert row[:2] == [0.5, 0.75]
    assert row[2] == 1.0 and np.isnan(row[3]) and row[4] == 0.5
