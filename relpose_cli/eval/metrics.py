"""Rotation accuracy metrics of the paper: errors of every ordered pair's relative rotation.

The global rotation (gauge) of a solution is arbitrary, so we never compare absolute rotations:
for every ordered pair (i, j), i != j, we compare R_j_from_i = R_j @ R_iᵀ of the prediction with
that of the ground truth (geodesic angle, "Rodrigues' formula" in the paper), in degrees.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch loads when a metric is computed, not for `relpose --help`
    import torch


def pair_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """All ordered pairs (i, j), i != j, of n cameras, row-major -> two (n*(n-1),) int arrays."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    keep = i != j
    return i[keep], j[keep]


def _as_tensor(R: np.ndarray | torch.Tensor) -> torch.Tensor:
    import torch

    return torch.as_tensor(np.asarray(R, dtype=np.float64))


def relative_rotation_errors(
    R_pred: np.ndarray | torch.Tensor, R_gt: np.ndarray | torch.Tensor
) -> np.ndarray:
    """(N, 3, 3) predicted and ground-truth R_cam_from_world -> (N*(N-1),) errors in degrees.

    Pair order is row-major over (i, j), i != j (see `pair_indices`). Both inputs must use the
    same camera convention; only relative rotations are compared, so any global rotation of
    either input leaves the errors unchanged.
    """
    Rp, Rg = _as_tensor(R_pred), _as_tensor(R_gt)
    if Rp.ndim != 3 or Rp.shape[1:] != (3, 3) or Rp.shape != Rg.shape:
        raise ValueError(
            f"need matching (N, 3, 3) rotations, got {tuple(Rp.shape)} and {tuple(Rg.shape)}"
        )
    from relpose_cli.geometry.rotations import geodesic_distance

    i, j = pair_indices(Rp.shape[0])
    rel_pred = Rp[j] @ Rp[i].transpose(-1, -2)
    rel_gt = Rg[j] @ Rg[i].transpose(-1, -2)
    return np.degrees(geodesic_distance(rel_pred, rel_gt).numpy())


def rotation_errors(
    R_pred: np.ndarray | torch.Tensor, R_gt: np.ndarray | torch.Tensor
) -> np.ndarray:
    """Geodesic angle in degrees between matching rotations (..., 3, 3) -> (...)."""
    from relpose_cli.geometry.rotations import geodesic_distance

    return np.degrees(geodesic_distance(_as_tensor(R_pred), _as_tensor(R_gt)).numpy())


def baseline_bands(baselines_deg) -> list[tuple[str, torch.Tensor]]:
    """(label, mask) of pairs by their true relative-rotation angle: 0-45°, 45-90°, 90-180°."""
    import torch

    b = torch.as_tensor(baselines_deg)
    bounds = ((0, 45), (45, 90), (90, 181))
    return [(f"{lo}-{min(hi, 180)}°", (b >= lo) & (b < hi)) for lo, hi in bounds]


def accuracy_row(errors_deg, baselines_deg) -> list[float]:
    """Acc@15 and Acc@30 over all pairs, then Acc@30 within each `baseline_bands` band (NaN
    where a band is empty): the row the benches print for each model or energy."""
    e = np.asarray(errors_deg, dtype=np.float64)
    bands = [accuracy(e[m.numpy()], 30) for _, m in baseline_bands(baselines_deg)]
    return [accuracy(e, 15), accuracy(e, 30), *bands]


def accuracy(errors: np.ndarray, threshold: float) -> float:
    """Fraction of errors (degrees) strictly below `threshold` degrees; NaN for no errors.

    Strictly below, so an error of exactly the threshold fails (the paper says "within"; on
    real data ties have probability zero).
    """
    errors = np.asarray(errors, dtype=np.float64)
    if errors.size == 0:
        return float("nan")
    return float(np.mean(errors < threshold))


def auc(errors: np.ndarray, max_threshold: float = 30.0) -> float:
    """Area under the accuracy-vs-threshold curve on [0, max_threshold], normalised to [0, 1].

    Equals the mean over errors of max(0, 1 - e / max_threshold): exact, no threshold grid.
    """
    errors = np.asarray(errors, dtype=np.float64)
    if errors.size == 0:
        return float("nan")
    return float(np.mean(np.clip(1.0 - errors / max_threshold, 0.0, None)))


def summarise_errors(errors: np.ndarray) -> dict[str, float]:
    """The per-sequence numbers we store: acc15, acc30, auc30, mean and median error (degrees)."""
    errors = np.asarray(errors, dtype=np.float64)
    return {
        "acc15": accuracy(errors, 15.0),
        "acc30": accuracy(errors, 30.0),
        "auc30": auc(errors, 30.0),
        "mean_error": float(np.mean(errors)) if errors.size else float("nan"),
        "median_error": float(np.median(errors)) if errors.size else float("nan"),
    }
