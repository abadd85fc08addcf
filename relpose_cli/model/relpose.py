"""The RelPose energy model f(R, I1, I2): backbone features, pair encoder, energy head."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from relpose_cli.config import ModelConfig
from relpose_cli.model.backbone import build_backbone
from relpose_cli.model.energy import EnergyHead
from relpose_cli.model.warp import warp_matrix, warp_scores

# diag(-1, -1, 1): PyTorch3D camera axes <-> OpenCV camera axes.
_FLIP = torch.diag(torch.tensor([-1.0, -1.0, 1.0]))


def opencv_to_official_rotation(R_2_from_1: Tensor) -> Tensor:
    """OpenCV R_2_from_1 = R2 R1ᵀ -> the official network's input R1ᵀR2 of raw CO3D rotations.

    CO3D stores row-vector PyTorch3D rotations with R_cv = F Rᵀ, so R = R_cvᵀ F and
    R1ᵀR2 = F R1_cv R2_cvᵀ F = F (R_2_from_1)ᵀ F.
    """
    flip = _FLIP.to(R_2_from_1)
    return flip @ R_2_from_1.transpose(-1, -2) @ flip


class RelPoseModel(nn.Module):
    """Energy-based pairwise relative-rotation model.

    `encode` gives one feature vector per image; `energies` scores candidate relative rotations
    R_j_from_i (OpenCV, R_j @ R_i.T) for pairs of those features.
    """

    def __init__(self, config: ModelConfig, pretrained_backbone: bool = True) -> None:
        super().__init__()
        self.config = config
        self.image_size = config.image_size
        self.backbone = build_backbone(config.backbone, pretrained_backbone, config.trainable_from)
        c = self.backbone.out_channels
        self.map_size = _map_size(config)
        if config.pair_encoder == "corr":
            self.reduce = nn.Conv2d(c, config.spatial_channels, 1)
            self.global_norm = nn.LayerNorm(c)
            pair_dim = 2 * c + self.map_size**4
        elif config.pair_encoder == "concat":
            pair_dim = 2 * c
        else:
            raise ValueError(f"unknown pair encoder {config.pair_encoder!r}")
        self.head = EnergyHead(pair_dim, config.hidden, config.num_bases, config.head_layout)
        if config.warp:
            if config.pair_encoder != "corr":
                raise ValueError("the warp energy needs pair_encoder='corr'")
            self.warp_scale = nn.Parameter(torch.tensor(10.0))

    # -- images -> features ------------------------------------------------------------------
    def features_from_map(self, fmap: Tensor) -> Tensor:
        """Backbone map (N, C, h, w) -> flat per-image features (N, D)."""
        pooled = fmap.mean((-2, -1))
        if self.config.pair_encoder == "concat":
            return pooled
        spatial = F.normalize(self.reduce(fmap).flatten(2), dim=1)  # (N, c', h·w), unit columns
        return torch.cat([self.global_norm(pooled), spatial.flatten(1)], -1)

    def encode(self, images: Tensor) -> Tensor:
        """(N, 3, S, S) ImageNet-normalised images -> (N, D) features."""
        return self.features_from_map(self.backbone(images))

    # -- pairs -> energies -------------------------------------------------------------------
    def pair_embedding(self, feat_i: Tensor, feat_j: Tensor) -> Tensor:
        """(P, D) features of images i and j -> (P, E) pair half of the energy.

        E = hidden (the first-layer pair half), followed with the warp energy by the
        hw·hw correlation of the two maps.
        """
        if self.config.pair_encoder == "concat":
            return self.head.embed_feature(torch.cat([feat_i, feat_j], -1))
        c = self.backbone.out_channels
        gi, si = feat_i[:, :c], self.spatial_maps(feat_i)
        gj, sj = feat_j[:, :c], self.spatial_maps(feat_j)
        corr = torch.einsum("pcm,pcn->pmn", si, sj).flatten(1)  # (P, hw·hw) cosine similarities
        parts = [self.head.embed_feature(torch.cat([gi, gj, corr], -1))]
        if self.config.warp:
            parts.append(corr)
        return torch.cat(parts, -1)

    def spatial_maps(self, feat: Tensor) -> Tensor:
        """Per-image features (P, D) of the corr encoder -> their (P, c', h·w) unit columns."""
        return feat[:, self.backbone.out_channels :].reshape(len(feat), -1, self.map_size**2)

    def query_embedding(self, R_j_from_i: Tensor, warp: bool = True) -> Tensor:
        """Candidate rotations (..., 3, 3), OpenCV -> (..., E') rotation half of the energy.

        E' = hidden (the first-layer rotation half), followed with the warp energy by the
        flattened warp matrix of each rotation (`model/warp.py`; left out with warp=False, for
        `pair_energies`).
        """
        R_in = R_j_from_i
        if self.config.rotation_input == "pytorch3d-row":
            R_in = opencv_to_official_rotation(R_j_from_i)
        parts = [self.head.query_embedding(R_in)]
        if self.config.warp and warp:
            parts.append(warp_matrix(R_j_from_i, self.map_size).flatten(-2))
        return torch.cat(parts, -1)

    def energy_terms(self, pair: Tensor, query: Tensor,
                     warp: Tensor | None = None) -> dict[str, Tensor]:
        """Pair halves (P, E) and rotation halves (Q, E') or (P, Q, E') -> each term's (P, Q)
        energies: "mlp", then "warp" where the model has it. warp: the (P, Q)
        warp scores when they were gathered already (the query then has no warp part)."""
        h = self.config.hidden
        terms = {"mlp": self.head(pair[:, :h], query[..., :h])}
        if self.config.warp:
            n = self.map_size**4
            if warp is None:
                warp = _bilinear(pair[:, h : h + n], query[..., h : h + n])
            terms["warp"] = self.warp_scale * warp
        return terms

    def score(self, pair: Tensor, query: Tensor) -> Tensor:
        """Pair halves (P, E) and rotation halves (Q, E') or (P, Q, E') -> energies (P, Q)."""
        return sum(self.energy_terms(pair, query).values())

    def pair_energies(self, pair: Tensor, R_j_from_i: Tensor, query: Tensor | None = None
                      ) -> Tensor:
        """Pair halves (P, E) and rotations (Q | P×Q, 3, 3) -> energies (P, Q), as
        `score(pair, query_embedding(R))`. Per-pair rotations share no rotation half, so their
        warp term is read off each pair's correlation at the landing cells (`warp_scores`)
        rather than through a (n², n²) warp matrix per (pair, rotation): the solvers' hot path.
        query: `query_embedding(R, warp=False)` when the caller has it already."""
        if not self.config.warp or R_j_from_i.ndim == 3:
            return self.score(pair, self.query_embedding(R_j_from_i))
        h, n = self.config.hidden, self.map_size**4
        warp = warp_scores(pair[:, h : h + n], R_j_from_i, self.map_size)
        if query is None:
            query = self.query_embedding(R_j_from_i, warp=False)
        return sum(self.energy_terms(pair, query, warp).values())

    def energies(self, feat_i: Tensor, feat_j: Tensor, R_j_from_i: Tensor) -> Tensor:
        """Features (P, D) x2 and rotations (Q, 3, 3) or (P, Q, 3, 3) -> energies (P, Q)."""
        return self.pair_energies(self.pair_embedding(feat_i, feat_j), R_j_from_i)

    def forward(self, images_i: Tensor, images_j: Tensor, R_j_from_i: Tensor) -> Tensor:
        """Images (P, 3, S, S) x2, rotations (Q | P×Q, 3, 3) -> energies (P, Q)."""
        return self.energies(self.encode(images_i), self.encode(images_j), R_j_from_i)


def _bilinear(pair: Tensor, query: Tensor) -> Tensor:
    """(P, n) with (Q, n) or (P, Q, n) -> (P, Q) inner products."""
    return pair @ query.T if query.ndim == 2 else torch.einsum("pn,pqn->pq", pair, query)


def _map_size(config: ModelConfig) -> int:
    if config.backbone == "resnet50-aa":
        return 1
    return -(-config.image_size // 32)


def tiny_model(image_size: int = 32, seed: int = 0) -> RelPoseModel:
    """A randomly initialised model without pretrained weights, for fast tests."""
    torch.manual_seed(seed)
    cfg = ModelConfig(image_size=image_size, spatial_channels=8, hidden=32)
    return RelPoseModel(cfg, pretrained_backbone=False).eval()
