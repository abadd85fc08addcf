"""The paper's direct-regression baseline: one relative rotation per image pair, no distribution.

Architecture (supplement, "Direct Pairwise Rotation Predictor"): the same backbone features as
RelPoseModel.encode, concatenated [f(I_i), f(I_j)], into an MLP of 6 Linear layers with a skip
connection (the input is concatenated again before the 4th layer) predicting Zhou et al.'s 6-D
representation of R_j_from_i (OpenCV, R_j @ R_iᵀ). Joint rotations come from a maximum spanning
tree over the pairwise predictions (`link_mst`), using the solvers' spanning-tree routine.

The paper links the regression with the spanning tree found by the energy model; a regressor has
no confidence of its own, so here the edge weight is the forward/backward consistency of each
pair, (1 + cos θ)/2 with θ the angle between R_j_from_i and (R_i_from_j)ᵀ.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.rotations import geodesic_distance, rotation_6d_to_matrix
from relpose_cli.io import atomic_path

FORMAT = "relpose.regression/1"


@dataclass(frozen=True)
class RegressionConfig:
    """Architecture of a regression baseline; stored in its checkpoint."""

    backbone: str = "efficientnet-lite0"
    image_size: int = 160
    hidden: int = 256
    trainable_from: int = 11


class RotationMLP(nn.Module):
    """6 Linear layers (ReLU between), input re-injected before layer 4 -> (P, 6)."""

    def __init__(self, in_dim: int, hidden: int = 256) -> None:
        super().__init__()
        self.first = nn.ModuleList(
            [nn.Linear(in_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, hidden)]
        )
        self.second = nn.ModuleList(
            [nn.Linear(hidden + in_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 6)]
        )

    def forward(self, x: Tensor) -> Tensor:
        h = x
        for layer in self.first:
            h = torch.relu(layer(h))
        h = torch.cat([h, x], -1)  # the skip connection
        for k, layer in enumerate(self.second):
            h = layer(h)
            if k < len(self.second) - 1:
                h = torch.relu(h)
        return h


class RegressionModel(nn.Module):
    """Direct relative-rotation regressor.

    backbone: any module mapping (N, 3, S, S) ImageNet-normalised images to (N, C, h, w) maps or
    (N, C) features, with `out_channels` = C (the registry in relpose_cli.model.backbone).
    """

    def __init__(self, backbone: nn.Module, image_size: int, hidden: int = 256,
                 config: RegressionConfig | None = None) -> None:
        super().__init__()
        self.backbone = backbone
        self.image_size = image_size
        self.config = config
        c = int(backbone.out_channels)
        self.mlp = RotationMLP(2 * c, hidden)

    def features_from_map(self, f: Tensor) -> Tensor:
        """Backbone output (N, C, h, w) or (N, C) -> (N, C) features (maps are average-pooled)."""
        return f.mean((-2, -1)) if f.ndim == 4 else f

    def encode(self, images: Tensor) -> Tensor:
        """(N, 3, S, S) -> (N, C) features."""
        return self.features_from_map(self.backbone(images))

    def predict(self, feat_i: Tensor, feat_j: Tensor) -> Tensor:
        """(P, C) features x2 -> (P, 3, 3) predicted R_j_from_i."""
        return rotation_6d_to_matrix(self.mlp(torch.cat([feat_i, feat_j], -1)))

    def forward(self, images_i: Tensor, images_j: Tensor) -> Tensor:
        return self.predict(self.encode(images_i), self.encode(images_j))


def build_regression_model(config: RegressionConfig, pretrained_backbone: bool = True
                           ) -> RegressionModel:
    """A regression baseline with a backbone from the shared registry."""
    from relpose_cli.model.backbone import build_backbone

    bb = build_backbone(config.backbone, pretrained_backbone, config.trainable_from)
    return RegressionModel(bb, config.image_size, config.hidden, config)


def regression_loss(R_pred: Tensor, R_gt: Tensor, kind: str = "geodesic") -> Tensor:
    """Mean loss over (..., 3, 3) predictions: 'geodesic' angle (radians) or squared 'frobenius'.

    The geodesic loss clamps away from 0 and π through `geodesic_distance`'s atan2 form, so its
    gradient stays finite.
    """
    if kind == "geodesic":
        return geodesic_distance(R_pred, R_gt).mean()
    if kind == "frobenius":
        return ((R_pred - R_gt) ** 2).sum((-2, -1)).mean()
    raise ValueError(f"unknown loss {kind!r}; use 'geodesic' or 'frobenius'")


@torch.no_grad()
def predict_all_pairs(model: RegressionModel, images: Tensor) -> Tensor:
    """(N, 3, S, S) images -> (N, N, 3, 3) float64 predicted R_j_from_i (identity diagonal)."""
    n = images.shape[0]
    feats = model.encode(images)
    i, j = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    pred = model.predict(feats[i.reshape(-1)], feats[j.reshape(-1)]).double()
    pred = pred.reshape(n, n, 3, 3)
    pred[torch.arange(n), torch.arange(n)] = torch.eye(3, dtype=torch.float64)
    return pred


def link_mst(pred: Tensor) -> Tensor:
    """Pairwise predictions (N, N, 3, 3) R_j_from_i -> rotations (N, 3, 3) with R_0 = I.

    Edge weight of {i, j}: consistency (1 + cos θ)/2 of pred[i, j] with pred[j, i]ᵀ; the tree is
    the solvers' maximum spanning tree, rotations propagate from camera 0. Each edge uses the
    chordal mean of the two directions' predictions (projected back onto SO(3)).
    """
    from relpose_cli.inference.solvers.mst import spanning_tree

    pred = pred.double()
    n = pred.shape[0]
    theta = geodesic_distance(pred, pred.transpose(0, 1).transpose(-1, -2))  # (N, N)
    weight = ((1.0 + torch.cos(theta)) / 2.0).numpy()
    np.fill_diagonal(weight, 0.0)
    order, parents = spanning_tree(weight)
    R = torch.eye(3, dtype=torch.float64).repeat(n, 1, 1)
    for child in order[1:]:
        parent = int(parents[child])
        rel = _project_so3(pred[parent, child] + pred[child, parent].T)
        R[child] = rel @ R[parent]
    return R


def _project_so3(M: Tensor) -> Tensor:
    """Nearest rotation to a (3, 3) matrix (SVD, determinant fixed to +1)."""
    U, _, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.det(U @ Vh))
    D = torch.diag(torch.tensor([1.0, 1.0, float(d)], dtype=M.dtype))
    return U @ D @ Vh


def regression_rotations(model: RegressionModel, images: Tensor) -> Tensor:
    """(N, 3, S, S) images -> (N, 3, 3) float64 R_cam_from_world by MST over pair predictions."""
    return link_mst(predict_all_pairs(model, images))


def save_regression(model: RegressionModel, path: str | Path, meta: dict | None = None) -> Path:
    """Write a regression checkpoint (atomically)."""
    if model.config is None:
        raise RelposeError("only models built with build_regression_model can be saved")
    payload = {"format": FORMAT, "config": dataclasses.asdict(model.config),
               "state_dict": model.state_dict(), "meta": meta or {}}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def load_regression(path: str | Path) -> RegressionModel:
    """Read a checkpoint written by `save_regression`; RelposeError if it is not one."""
    from relpose_cli.model.weights import read_checkpoint

    data = read_checkpoint(path)
    if data.get("format") != FORMAT:
        raise RelposeError(f"{path}: not a regression-baseline checkpoint (format {FORMAT})")
    try:
        config = RegressionConfig(**data["config"])
        model = build_regression_model(config, pretrained_backbone=False)
        model.load_state_dict(data["state_dict"], strict=True)
    except (KeyError, TypeError, RuntimeError) as e:
        raise RelposeError(f"{path}: bad regression checkpoint ({type(e).__name__})") from None
    return model.eval()
