"""The frame energy: a matrix-Fisher term tr(Rᵀ A_j A_iᵀ) over the two images' predicted axes."""

import math

import pytest
import torch
from scipy.spatial.transform import Rotation

from relpose_cli.config import ModelConfig, preset
from relpose_cli.geometry.rotations import geodesic_distance, random_rotations
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.model.relpose import RelPoseModel
from relpose_cli.model.weights import init_from, save_checkpoint
from relpose_cli.train.trainer import TrainStep

CFG = ModelConfig(image_size=64, spatial_channels=8, hidden=32, warp=True, frame=True)


def _model(seed: int = 0) -> RelPoseModel:
    torch.manual_seed(seed)
    return RelPoseModel(CFG, pretrained_backbone=False).eval()


def test_frame_energy_is_the_sum_over_axes_of_carried_dot_products():
    model = _model()
    grid = healpix_grid(1)
    with torch.no_grad():
        feats = model.encode(torch.randn(4, 3, 64, 64))
        terms = model.energy_terms(
            model.pair_embedding(feats[:2], feats[2:]), model.query_embedding(grid)
        )
        Ai, Aj = model.frame_axes(feats[:2]), model.frame_axes(feats[2:])
    expected = torch.einsum("qab,pbk,pak->pq", grid, Ai, Aj)  # Σ_k (R a_ik) · a_jk
    assert set(terms) == {"mlp", "warp", "frame"}
    assert torch.allclose(terms["frame"], expected, atol=1e-5)


def test_frame_energy_peaks_where_the_axes_of_one_image_land_on_the_others():
    model = _model()
    grid = healpix_grid(1)
    true = 123
    A_i = torch.from_numpy(Rotation.random(random_state=3).as_matrix()).float() * 2.0
    A_j = grid[true] @ A_i
    other_halves = torch.zeros(1, CFG.hidden + model.map_size**4)  # MLP and warp parts
    pair = torch.cat([other_halves, (A_j @ A_i.T).reshape(1, 9)], -1)
    frame = model.energy_terms(pair, model.query_embedding(grid))["frame"][0]
    best = grid[int(frame.argmax())]
    assert math.degrees(float(geodesic_distance(best, grid[true]))) < 1e-3
    # tr(Rᵀ R*) · |a|² = 4 (1 + 2 cos θ): the energy falls with the angle from the peak
    assert torch.isclose(frame.max(), torch.tensor(12.0), atol=1e-4)


def test_shared_and_per_pair_rotations_score_alike_and_have_gradients():
    model = _model(1)
    feats = model.encode(torch.randn(3, 3, 64, 64))
    R = healpix_grid(1)[:7].clone().requires_grad_(True)
    shared = model.energies(feats[:2], feats[1:], R)
    per_pair = model.energies(feats[:2], feats[1:], R.expand(2, 7, 3, 3))
    assert torch.allclose(shared, per_pair, atol=1e-5)
    shared.sum().backward()
    assert R.grad is not None and R.grad.abs().sum() > 0


def test_init_from_a_warp_checkpoint_leaves_only_the_frame_head_fresh(tmp_path):
    old = RelPoseModel(ModelConfig(**{**CFG.to_dict(), "frame": False}), pretrained_backbone=False)
    save_checkpoint(old, tmp_path / "old.pt")
    fresh = init_from(_model(), tmp_path / "old.pt")
    assert sorted(fresh) == [
        "frame_head.0.bias", "frame_head.0.weight", "frame_head.2.bias", "frame_head.2.weight"
    ]
    assert preset("lite0-synthetic-frame").frame and not preset("lite0-synthetic").frame


def test_up_weight_adds_the_cosine_loss_of_the_third_axis_to_the_up_axis():
    model = _model(2)
    trunk_acts = model.backbone.trunk(torch.randn(6, 3, 64, 64))
    R = random_rotations(6, torch.Generator().manual_seed(4))
    grid = healpix_grid(1)

    def loss(weight: float) -> tuple[torch.Tensor, TrainStep]:
        step = TrainStep(model, shared_negatives=True, up_weight=weight)
        value, _ = step(trunk_acts, R, 3, 16, grid, torch.Generator().manual_seed(5))
        return value, step

    plain, _ = loss(0.0)
    supervised, step = loss(0.5)
    feats = model.features_from_map(model.backbone.tail(trunk_acts))
    third = model.frame_axes(feats)[:, :, 2]
    up_cam = R[:, :, 2]  # R @ (0, 0, 1): the object's +Z in each camera
    cos = torch.nn.functional.cosine_similarity(third, up_cam, dim=-1)
    assert torch.isclose(supervised - plain, 0.5 * (1 - cos).mean(), atol=1e-5)
    assert step.parts["nll"] == pytest.approx(float(plain.detach()), abs=1e-5)
    expected_deg = torch.rad2deg(torch.acos(cos.clamp(-1, 1))).mean()
    assert step.parts["up_err"] == pytest.approx(float(expected_deg.detach()), abs=1e-3)
    model.zero_grad()
    (supervised - plain).backward()
    assert model.frame_head[2].weight.grad.abs().sum() > 0


def test_up_weight_needs_the_frame_energy():
    no_frame = RelPoseModel(ModelConfig(**{**CFG.to_dict(), "frame": False}), False)
    with pytest.raises(ValueError, match="frame"):
        TrainStep(no_frame, up_weight=1.0)
