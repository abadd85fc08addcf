"""Which N frames of a sequence to evaluate on: the paper's "Uniform" and "Random" protocols.

`uniform`: np.linspace(0, n - 1, N, endpoint=False) rounded down (see `uniform_indices`).
`random`: N distinct indices drawn with a seed derived from (seed, sequence name, N), sorted.
Sequences with fewer than N frames are skipped (the caller counts them).
"""

from __future__ import annotations

import hashlib

import numpy as np

from relpose_cli.errors import RelposeError

SAMPLINGS = ("uniform", "random")


def uniform_indices(n_frames: int, n: int) -> np.ndarray:
    """N evenly spaced frame indices: floor(np.linspace(0, n_frames - 1, N, endpoint=False)).

    Starts at frame 0; the spacing is (n_frames - 1) / N, so the last sampled frame stays clear of
    the end of the video (the turntable loop closes there). Distinct whenever n_frames >= N + 1;
    for n_frames == N this would repeat a frame, so we return all frames 0..N-1 instead.
    -> (N,) int64, sorted.
    """
    if n > n_frames:
        raise ValueError(f"cannot take {n} frames from {n_frames}")
    idx = np.floor(np.linspace(0, n_frames - 1, n, endpoint=False)).astype(np.int64)
    if len(np.unique(idx)) < n:
        idx = np.arange(n, dtype=np.int64)
    return idx


def sequence_seed(seed: int, *keys: object) -> int:
    """A 63-bit seed from a base seed and keys (e.g. sequence name, N): stable across processes
    and machines (unlike hash()), so shards and reruns draw the same frames."""
    text = "/".join([str(seed), *map(str, keys)])
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") >> 1


def random_indices(n_frames: int, n: int, seed: int) -> np.ndarray:
    """N distinct frame indices drawn without replacement with `seed`, sorted -> (N,) int64."""
    if n > n_frames:
        raise ValueError(f"cannot take {n} frames from {n_frames}")
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_frames, size=n, replace=False)).astype(np.int64)


def sample_indices(
    n_frames: int, n: int, sampling: str, seed: int = 0, key: str = ""
) -> np.ndarray | None:
    """Frame indices for one sequence, or None when it has fewer than N frames (skip it).

    `key` (the sequence name) makes random draws differ between sequences but not between runs.
    """
    if sampling not in SAMPLINGS:
        raise RelposeError(f"unknown sampling {sampling!r}; choose one of {', '.join(SAMPLINGS)}")
    if n < 1:
        raise RelposeError(f"N must be at least 1, got {n}")
    if n_frames < n:
        return None
    if sampling == "uniform":
        return uniform_indices(n_frames, n)
    return random_indices(n_frames, n, sequence_seed(seed, key, n))


def draws(n_frames: int, n: int, random_draws: int, seed: int = 0) -> list[tuple[str, np.ndarray]]:
    """("uniform", indices) then ("random k", indices) for k < random_draws: the frame subsets
    the benches score a posed photo set on."""
    out = [("uniform", uniform_indices(n_frames, n))]
    return out + [(f"random {k}", random_indices(n_frames, n, seed + k))
                  for k in range(random_draws)]
