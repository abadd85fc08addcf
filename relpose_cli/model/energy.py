"""The energy head: positional encoding of the flattened rotation plus an MLP giving f(R, I1, I2).

The positional encoding has the official RelPose layout (entry-major, no π factor): for the 9
entries x of the flattened matrix, x[..., None] · 2^k (k = 0..num_bases-1) is flattened to 9·L
values, then [sin(·), cos(·)] gives 18·L = 144 dims for L = 8.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class PositionalEncoding(nn.Module):
    """Fourier features of flattened rotation matrices: (..., 3, 3) -> (..., 18·num_bases)."""

    def __init__(self, num_bases: int = 8) -> None:
        super().__init__()
        self.register_buffer("embedding", 2.0 ** torch.arange(num_bases, dtype=torch.float32))

    @property
    def out_dim(self) -> int:
        return 18 * self.embedding.numel()

    def forward(self, R: Tensor) -> Tensor:
        x = R.reshape(R.shape[:-2] + (9, 1)) * self.embedding.to(R.dtype)
        x = x.reshape(R.shape[:-2] + (-1,))
        return torch.cat([torch.sin(x), torch.cos(x)], -1)


class EnergyHead(nn.Module):
    """MLP over (pair feature, rotation) -> energy; the paper's 3-layer head.

    `embed_feature` maps the pair feature to `hidden`, `embed_query` maps the encoded rotation to
    `hidden`; they are summed, then LeakyReLU → Linear → LeakyReLU → Linear → (LeakyReLU) →
    Linear(1).
    The pair half is computed once per pair, the rotation half once per candidate.
    """

    def __init__(self, pair_dim: int, hidden: int = 256, num_bases: int = 8, layout: str = "v2"):
        super().__init__()
        self.encoding = PositionalEncoding(num_bases)
        self.embed_feature = nn.Linear(pair_dim, hidden)
        self.embed_query = nn.Linear(self.encoding.out_dim, hidden)
        if layout == "v2":
            self.layers = nn.Sequential(
                nn.LeakyReLU(), nn.Linear(hidden, hidden), nn.LeakyReLU(),
                nn.Linear(hidden, hidden), nn.LeakyReLU(), nn.Linear(hidden, 1),
            )  # fmt: skip
        elif layout == "v1":
            self.layers = nn.Sequential(
                nn.LeakyReLU(), nn.Linear(hidden, hidden), nn.LeakyReLU(),
                nn.Linear(hidden, hidden), nn.Linear(hidden, 1),
            )  # fmt: skip
        else:
            raise ValueError(f"unknown head layout {layout!r}")

    def query_embedding(self, R: Tensor) -> Tensor:
        """(..., 3, 3) rotations -> (..., hidden)."""
        return self.embed_query(self.encoding(R))

    def forward(self, pair_embedding: Tensor, query_embedding: Tensor) -> Tensor:
        """pair (P, hidden) and queries (Q, hidden) or (P, Q, hidden) -> energies (P, Q)."""
        h = pair_embedding[:, None, :] + (
            query_embedding[None] if query_embedding.ndim == 2 else query_embedding
        )
        return self.layers(h)[..., 0]
