"""Training sequences in memory: crops, rotations, and the frozen trunk's cached activations.

Any source (our render cache, CO3D-format data) is reduced to sequences of V crops with
OpenCV rotations; the trainer only sees a `SequenceBank`.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from relpose_cli.errors import RelposeError
from relpose_cli.model.backbone import normalise_images


@dataclass
class SequenceBank:
    """V-view sequences stacked: images (M, S, S, 3) uint8, R (M, 3, 3), seq (M,) sequence ids."""

    images: Tensor
    R: Tensor
    seq: Tensor
    categories: list[str] = field(default_factory=list)
    symmetric: Tensor | None = None  # (num_sequences,) bool
    trunk: Tensor | None = None  # (M, C, h, w) float16 cached frozen activations

    @property
    def num_sequences(self) -> int:
        return int(self.seq.max()) + 1 if len(self.seq) else 0

    def views_of(self, s: int) -> Tensor:
        return torch.nonzero(self.seq == s)[:, 0]

    def random_pairs(self, n: int, seed: int) -> list[tuple[int, int]]:
        """n (view, view) index pairs: a random sequence, then two distinct random views of it."""
        g = torch.Generator().manual_seed(seed)
        pairs = []
        for _ in range(n):
            views = self.views_of(int(torch.randint(self.num_sequences, (1,), generator=g)))
            a, b = views[torch.randperm(len(views), generator=g)[:2]]
            pairs.append((int(a), int(b)))
        return pairs

    def subset(self, sequences: Iterable[int]) -> SequenceBank:
        keep = sorted(set(int(s) for s in sequences))
        remap = {s: i for i, s in enumerate(keep)}
        mask = torch.isin(self.seq, torch.tensor(keep, dtype=self.seq.dtype))
        seq = torch.tensor([remap[int(s)] for s in self.seq[mask]], dtype=torch.long)
        return SequenceBank(
            self.images[mask],
            self.R[mask],
            seq,
            [self.categories[s] for s in keep] if self.categories else [],
            self.symmetric[keep] if self.symmetric is not None else None,
            self.trunk[mask] if self.trunk is not None else None,
        )


def _read_shard(shard: Path) -> tuple[np.ndarray, np.ndarray, list[str], list[str]]:
    """(images (B, V, S, S, 3), rotations (B, V, 3, 3), categories, symmetry labels) of a shard."""
    try:
        with np.load(shard, allow_pickle=False) as z:
            im, R = z["images"], z["rotations"]
            cat = [str(c) for c in z["categories"]] if "categories" in z else ["?"] * len(im)
            sym = [str(s) for s in z["symmetry"]] if "symmetry" in z else ["none"] * len(im)
    except (OSError, KeyError, ValueError) as e:
        raise RelposeError(f"cannot read render shard {shard}: {e}") from None
    if im.ndim != 5 or R.shape != im.shape[:2] + (3, 3):
        raise RelposeError(
            f"render shard {shard}: images {im.shape} and rotations {R.shape} disagree"
        )
    return im, R, cat, sym


def _shards_in_order(shards: list[Path], max_sequences: int | None) -> Iterator[tuple]:
    """`_read_shard` of each shard in order: all of them on up to 8 threads (zlib releases the
    GIL, so a cache of many shards decompresses that much faster), or one after the other until
    `max_sequences` are read."""
    if max_sequences:
        n = 0
        for shard in shards:
            part = _read_shard(shard)
            yield part
            n += len(part[0])
            if n >= max_sequences:
                return
        return
    with ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1))) as pool:
        yield from pool.map(_read_shard, shards)


def load_render_cache(folder: str | Path, max_sequences: int | None = None) -> SequenceBank:
    """Read every `.npz` shard of a render cache (images (B,V,S,S,3) uint8, rotations (B,V,3,3))."""
    folder = Path(folder)
    shards = sorted(folder.glob("*.npz"))
    if not shards:
        raise RelposeError(
            f"no .npz shards in {folder} "
            "(render some with python -m relpose_cli.synthetic.sequences)"
        )
    images, rots, seqs, cats, syms = [], [], [], [], []
    n = 0
    for im, R, cat, sym in _shards_in_order(shards, max_sequences):
        B, V = im.shape[:2]
        images.append(torch.from_numpy(im.reshape(B * V, *im.shape[2:])))
        rots.append(torch.from_numpy(R.reshape(B * V, 3, 3).astype(np.float32)))
        seqs.append(torch.arange(n, n + B).repeat_interleave(V))
        cats += cat
        syms += [s != "none" for s in sym]
        n += B
    seq = torch.cat(seqs)
    bank = SequenceBank(torch.cat(images), torch.cat(rots), seq, cats, torch.tensor(syms))
    if max_sequences and n > max_sequences:
        bank = bank.subset(range(max_sequences))
    return bank


def to_network_input(images: Tensor, size: int) -> Tensor:
    """(M, S, S, 3) uint8 -> (M, 3, size, size) ImageNet-normalised float32, on their device."""
    x = images.permute(0, 3, 1, 2).float() / 255.0
    if x.shape[-1] != size:
        x = torch.nn.functional.interpolate(
            x, size=(size, size), mode="bilinear", antialias=True, align_corners=False
        )
    return normalise_images(x)


@torch.no_grad()
def cache_trunk(bank: SequenceBank, trunk, size: int, batch: int = 64, progress=None,
                device: torch.device | str | None = None) -> None:
    """Run the frozen trunk once over every image and keep its activations in float16.

    device: where the trunk runs and the activations stay (the trunk module must be there
    already); None = the CPU. Images travel as uint8 and are normalised there."""
    outs = []
    task = (
        progress.add_task("caching frozen features", total=len(bank.images)) if progress else None
    )
    for start in range(0, len(bank.images), batch):
        images = bank.images[start : start + batch]
        x = to_network_input(images if device is None else images.to(device), size)
        outs.append(trunk(x).half())
        if progress:
            progress.advance(task, len(x))
    bank.trunk = torch.cat(outs)
