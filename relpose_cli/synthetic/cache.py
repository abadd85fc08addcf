"""Reading a render cache back: the `.npz` shards `sequences.build_cache` writes, streamed
(`iter_cache`) or indexed as a torch Dataset (`ShardDataset`).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from relpose_cli.errors import RelposeError


def shard_paths(cache_dir: str | Path) -> list[Path]:
    """Sorted shard files of a cache folder (raises when there are none)."""
    paths = sorted(Path(cache_dir).glob("shard_*.npz"))
    if not paths:
        raise RelposeError(f"no rendered shards (shard_*.npz) in {cache_dir}")
    return paths


def iter_cache(cache_dir: str | Path) -> Iterator[tuple[np.ndarray, np.ndarray, dict]]:
    """Stream (images (V, S, S, 3) uint8, R (V, 3, 3) float32, info dict) over all shards."""
    for p in shard_paths(cache_dir):
        with np.load(p) as z:
            imgs, rots = z["images"], z["rotations"]
            names, cats, syms = z["names"], z["categories"], z["symmetry"]
        for i in range(len(imgs)):
            yield imgs[i], rots[i], dict(name=str(names[i]), category=str(cats[i]),
                                         symmetry=str(syms[i]))


def _torch_dataset_base():
    try:
        from torch.utils.data import Dataset
    except ImportError:  # pragma: no cover - torch is a dependency
        return object
    return Dataset


class ShardDataset(_torch_dataset_base()):  # type: ignore[misc]
    """Sequences from cache shards: item i -> (images (V, S, S, 3) uint8, R (V, 3, 3) float32).

    Shards are decompressed on first use and kept (all of them by default: 2000 sequences of
    8 views at S = 160 take ~1.2 GB); set `max_cached` to bound memory.
    """

    def __init__(self, cache_dir: str | Path, max_cached: int | None = None) -> None:
        self.paths = shard_paths(cache_dir)
        self.index: list[tuple[int, int]] = []
        self.meta: list[dict] = []
        for k, p in enumerate(self.paths):
            with np.load(p) as z:
                names, cats, syms = z["names"], z["categories"], z["symmetry"]
            for i in range(len(names)):
                self.index.append((k, i))
                self.meta.append(dict(name=str(names[i]), category=str(cats[i]),
                                      symmetry=str(syms[i])))
        self.max_cached = max_cached
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.index)

    def _shard(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k not in self._cache:
            if self.max_cached is not None and len(self._cache) >= self.max_cached:
                self._cache.pop(next(iter(self._cache)))
            with np.load(self.paths[k]) as z:
                self._cache[k] = (z["images"], z["rotations"])
        return self._cache[k]

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        k, j = self.index[i]
        imgs, rots = self._shard(k)
        return imgs[j], rots[j]
