"""The sphere-proxy warp energy: cell geometry, and its peak at the rotation that moved the map."""

import math

import torch

from relpose_cli.config import ModelConfig
from relpose_cli.geometry.rotations import geodesic_distance
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.model.relpose import RelPoseModel
from relpose_cli.model.warp import warp_matrix, warp_scores
from relpose_cli.model.weights import init_from, save_checkpoint


def _roll(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_identity_maps_each_cell_on_the_sphere_to_itself():
    W = warp_matrix(torch.eye(3), 5)
    assert torch.count_nonzero(W - torch.diag(W.diagonal())) == 0
    assert torch.count_nonzero(W.diagonal()) == 21  # all cells but the four corners
    assert W.diagonal()[12] == W.diagonal().max()  # the centre faces the camera squarely


def test_roll_moves_cells_where_the_image_turns():
    W = warp_matrix(_roll(90.0), 5)
    # OpenCV axes: a +90° roll about z takes (x, y) to (-y, x): cell (row 2, col 3) -> (3, 2)
    assert int(W[2 * 5 + 3].argmax()) == 3 * 5 + 2
    assert torch.isclose(W[2 * 5 + 3].sum(), W[2 * 5 + 3].max())


def test_a_half_turn_about_y_leaves_nothing_visible():
    half = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))
    assert warp_matrix(half, 5).abs().sum() == 0


def test_warp_score_of_matching_maps_peaks_at_the_true_rotation():
    grid = healpix_grid(1)
    W = warp_matrix(grid, 5).flatten(1)
    true = 37
    corr = W[true] / W[true].norm()  # a correlation that agrees exactly with one warp
    best = grid[int((W @ corr).argmax())]
    assert float(geodesic_distance(best, grid[true])) * 180 / math.pi < 1e-3


def test_batched_rotations_agree_with_single_ones():
    R = torch.stack([_roll(30.0), _roll(-75.0)])
    assert torch.allclose(warp_matrix(R, 5)[1], warp_matrix(R[1], 5))


def test_model_with_warp_scores_shared_and_per_pair_rotations_alike(tmp_path):
    cfg = ModelConfig(image_size=64, spatial_channels=8, hidden=32, warp=True)
    torch.manual_seed(0)
    model = RelPoseModel(cfg, pretrained_backbone=False).eval()
    with torch.no_grad():
        feats = model.encode(torch.randn(3, 3, 64, 64))
        R = healpix_grid(1)[:7]
        shared = model.energies(feats[:2], feats[1:], R)
        per_pair = model.energies(feats[:2], feats[1:], R.expand(2, 7, 3, 3))
        assert torch.allclose(shared, per_pair, atol=1e-5)
        model.warp_scale.fill_(0.0)
        assert not torch.allclose(model.energies(feats[:2], feats[1:], R), shared)


def _random_rotations(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    from scipy.spatial.transform import Rotation

    n = math.prod(shape)
    R = Rotation.random(n, random_state=seed).as_matrix()
    return torch.tensor(R, dtype=torch.float32).reshape(*shape, 3, 3)


def test_gathered_warp_scores_equal_the_warp_matrix_product():
    for size in (5, 7):
        R = _random_rotations((4, 30), seed=size)
        R[:, 0] = torch.eye(3)  # includes the identity: every tap on a cell centre
        corr = torch.randn(4, size**4)
        dense = torch.einsum("pn,pqn->pq", corr, warp_matrix(R, size).flatten(-2))
        assert torch.allclose(warp_scores(corr, R, size), dense, atol=1e-5)


def test_pair_energies_equal_the_query_embedding_path_and_have_gradients():
    cfg = ModelConfig(image_size=64, spatial_channels=8, hidden=32, warp=True)
    torch.manual_seed(2)
    model = RelPoseModel(cfg, pretrained_backbone=False).eval()
    feats = model.encode(torch.randn(3, 3, 64, 64)).detach()
    pair = model.pair_embedding(feats[:2], feats[1:]).detach()
    R = _random_rotations((2, 9), seed=3)
    with torch.no_grad():
        via_query = model.score(pair, model.query_embedding(R))
        assert torch.allclose(model.pair_energies(pair, R), via_query, atol=1e-4)
        shared = R[0]
        assert torch.allclose(model.pair_energies(pair, shared),
                              model.score(pair, model.query_embedding(shared)))
    R = R.clone().requires_grad_(True)
    model.pair_energies(pair, R).sum().backward()
    assert torch.isfinite(R.grad).all() and R.grad.abs().sum() > 0


def test_init_from_a_checkpoint_without_warp_keeps_the_new_scale(tmp_path):
    base = ModelConfig(image_size=64, spatial_channels=8, hidden=32)
    torch.manual_seed(0)
    old = RelPoseModel(base, pretrained_backbone=False)
    save_checkpoint(old, tmp_path / "old.pt")
    new = RelPoseModel(ModelConfig(**{**base.to_dict(), "warp": True}), pretrained_backbone=False)
    assert init_from(new, tmp_path / "old.pt") == ["warp_scale"]
    key = "head.embed_query.weight"
    assert torch.allclose(new.state_dict()[key], old.state_dict()[key], atol=1e-3)


def test_warp_energy_has_gradients_for_gradient_ascent():
    cfg = ModelConfig(image_size=64, spatial_channels=8, hidden=32, warp=True)
    torch.manual_seed(1)
    model = RelPoseModel(cfg, pretrained_backbone=False).eval()
    feats = model.encode(torch.randn(2, 3, 64, 64)).detach()
    R = _roll(20.0)[None].clone().requires_grad_(True)
    model.energies(feats[:1], feats[1:], R).sum().backward()
    assert R.grad is not None and torch.isfinite(R.grad).all() and R.grad.abs().sum() > 0


def test_coarse_to_fine_table_entries_are_the_model_energies():
    """Refined cells of the fast table hold exactly what the warp model gives for them."""
    from relpose_cli.inference.pairwise import compute_table

    cfg = ModelConfig(image_size=64, spatial_channels=8, hidden=32, warp=True)
    torch.manual_seed(1)
    model = RelPoseModel(cfg, pretrained_backbone=False).eval()
    with torch.no_grad():
        feats = model.encode(torch.randn(3, 3, 64, 64))
        fast = compute_table(model, feats, level=2, coarse_level=1, top_cells=4)
        best = fast.best()[0]
        grid = healpix_grid(2)
        for i, j in [(0, 1), (2, 0)]:
            k = int(best[i, j])
            direct = model.energies(feats[i : i + 1], feats[j : j + 1], grid[k : k + 1])
            assert torch.isclose(fast.energies[i, j, k], direct[0, 0], atol=1e-5)
