"""Dense votes: the geometry peaks at the true rotation, matches, the heads file, the scorer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from relpose_cli.data.images import CROP_SCALE
from relpose_cli.errors import RelposeError
from relpose_cli.geometry.rotations import geodesic_distance
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.inference.pairwise import ModelScorer, compute_table, encode_images
from relpose_cli.model.dense_votes import (
    DenseHeads,
    DenseVotes,
    build_votes,
    load_heads,
    mutual_matches,
    object_cells,
    photo_crop_intrinsics,
    save_heads,
)
from relpose_cli.synthetic import sequences
from tests.test_pairwise_table import FakeModel, fake_images

SIZE, FOCAL = 160, 170.0
K = np.array([[FOCAL, 0, 80.0], [0, FOCAL, 80.0], [0, 0, 1.0]])


def sphere_matches(R: np.ndarray, n: int = 80, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (M, 2) x2 of points on the object's sphere seen by both cameras, which face its
    centre at unit distance: x_i = K (X + t), x_j = K (R X + t), t = (0, 0, 1)."""
    r = math.sin(math.atan(SIZE / (2 * CROP_SCALE * FOCAL)))
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(20 * n, 3))
    X = r * d / np.linalg.norm(d, axis=1, keepdims=True)
    t = np.array([0.0, 0.0, 1.0])
    Y = X @ R.T
    seen = (X[:, 2] < -0.2 * r) & (Y[:, 2] < -0.2 * r)  # facing both cameras
    X, Y = X[seen][:n], Y[seen][:n]

    def project(P: np.ndarray) -> np.ndarray:
        uv = (P + t) @ K.T
        return uv[:, :2] / uv[:, 2:]

    return project(X), project(Y)


def one_pair(p_i: np.ndarray, p_j: np.ndarray) -> DenseVotes:
    n = len(p_i)
    src = torch.zeros(2, 2, n, 2)
    dst = torch.zeros(2, 2, n, 2)
    valid = torch.zeros(2, 2, n, dtype=torch.bool)
    src[0, 1], dst[0, 1], valid[0, 1] = torch.from_numpy(p_i), torch.from_numpy(p_j), True
    return DenseVotes(src, dst, valid, torch.from_numpy(np.stack([K, K])).float(), SIZE, 1.0)


@pytest.mark.parametrize("angle", [20.0, 50.0, 80.0])
def test_votes_peak_at_the_true_rotation(angle):
    R = Rotation.from_euler("yx", [angle, 10.0], degrees=True).as_matrix()
    votes = one_pair(*sphere_matches(R))
    grid = healpix_grid(2)
    candidates = torch.cat([grid, torch.from_numpy(R).float()[None]])
    ll = votes.terms(torch.tensor([0]), torch.tensor([1]), candidates)[0]
    assert int(ll.argmax()) == len(grid)  # the truth beats all 4,608 grid rotations
    # on a grid without the truth, a rotation that overshoots it keeps the matches on its
    # longer segments: the best of the 36,864 rotations (spacing ~7.5°) is still near it
    fine = healpix_grid(3)
    best = fine[int(votes.terms(torch.tensor([0]), torch.tensor([1]), fine)[0].argmax())]
    assert math.degrees(float(geodesic_distance(best, torch.from_numpy(R).float()))) < 12.0


def with_junk(R: np.ndarray, n: int, junk: int, seed: int) -> DenseVotes:
    """One pair's votes: n true sphere matches under R, then `junk` random ones."""
    p_i, p_j = sphere_matches(R, n=n)
    rng = np.random.default_rng(seed)
    junk_i, junk_j = rng.uniform(20, 140, (junk, 2)), rng.uniform(20, 140, (junk, 2))
    return one_pair(np.concatenate([p_i, junk_i]), np.concatenate([p_j, junk_j]))


def peak_error(votes: DenseVotes, R: np.ndarray) -> float:
    """Degrees between R and the best of the 36,864 level-3 rotations under the votes."""
    grid = healpix_grid(3)
    best = grid[int(votes.terms(torch.tensor([0]), torch.tensor([1]), grid)[0].argmax())]
    return math.degrees(float(geodesic_distance(best, torch.from_numpy(R).float())))


def test_outliers_do_not_move_the_peak():
    R = Rotation.from_euler("y", 40.0, degrees=True).as_matrix()
    assert peak_error(with_junk(R, 60, 40, seed=1), R) < 15.0


def test_per_pair_rotations_equal_shared_ones_and_blur_widens():
    R = Rotation.from_euler("y", 30.0, degrees=True).as_matrix()
    votes = one_pair(*sphere_matches(R, n=30))
    grid = healpix_grid(1)
    ii, jj = torch.tensor([0, 1]), torch.tensor([1, 0])
    shared = votes.terms(ii, jj, grid)
    per_pair = votes.terms(ii, jj, grid.expand(2, -1, -1, -1))
    assert torch.allclose(shared, per_pair, atol=1e-3)
    assert torch.all(shared[1] == 0)  # (1, 0) has no matches in this fixture
    assert not torch.allclose(votes.terms(ii, jj, grid, blur=4.0), shared)


def test_inlier_priors_weigh_each_match():
    R = Rotation.from_euler("y", 40.0, degrees=True).as_matrix()
    votes = with_junk(R, 40, 60, seed=2)

    def error(prior: torch.Tensor) -> float:
        votes.inlier_prior = prior[None, None].expand(2, 2, -1)
        return peak_error(votes, R)

    good, bad = torch.full((40,), 0.9), torch.full((60,), 0.9)
    assert error(torch.cat([good, bad * 0.01])) < 15.0  # the junk barely votes
    assert error(torch.cat([good * 0.01, bad])) > 20.0  # the junk outvotes the true matches
    votes.inlier_prior = torch.zeros(2, 2, 100)
    assert torch.all(votes.terms(torch.tensor([0]), torch.tensor([1]), healpix_grid(1)) == 0)


def test_confident_matches_and_the_cap():
    a = torch.nn.functional.normalize(torch.eye(4) + 0.3 * torch.rand(4, 4), dim=0)
    b = a[:, [2, 0, 3, 1]]
    b[:, 3] = torch.nn.functional.normalize(b[:, 3] + a[:, 2], dim=0)  # a blurred copy of cell 1
    desc, obj = torch.stack([a, b]), torch.ones(2, 4, dtype=torch.bool)
    votes = build_votes(desc, obj, np.stack([K, K]), 16, confidence=0.01)
    prior = votes.inlier_prior[0, 1][votes.valid[0, 1]]
    assert torch.all((prior > 0) & (prior < 1))
    capped = build_votes(desc, obj, np.stack([K, K]), 16, confidence=0.01, max_matches=2)
    assert int(capped.valid[0, 1].sum()) == 2
    kept = capped.inlier_prior[0, 1][capped.valid[0, 1]]
    assert torch.allclose(kept.sort().values, prior.sort().values[-2:])  # the two best
    assert build_votes(desc, obj, np.stack([K, K]), 16).inlier_prior is None


def test_crop_intrinsics_match_the_renderer():
    full = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    box = (200.0, 100.0, 400.0, 300.0)
    mine = photo_crop_intrinsics(500.0, box, 640, 480, SIZE)
    assert np.allclose(mine, sequences.crop_intrinsics(full, np.array(box), SIZE))


def test_mutual_matches_and_object_cells_only():
    a = torch.eye(4)  # 4 unit descriptors, cell k matches cell k
    b = torch.eye(4)[:, [2, 0, 3, 1]]
    src, dst = mutual_matches(a, b)
    assert src.tolist() == [0, 1, 2, 3] and dst.tolist() == [1, 3, 0, 2]
    desc = torch.stack([a, b])  # (2, d, n) with n = 4 cells (2 x 2)
    obj = torch.tensor([[True, True, False, True], [True, True, True, True]])
    votes = build_votes(desc, obj, np.stack([K, K]), 16)
    there = votes.valid[0, 1].sum()
    assert there == 3  # cell 2 of image 0 is background
    assert torch.equal(votes.src[0, 1, :there], votes.dst[1, 0, :there])
    mask = np.zeros((16, 16), bool)
    mask[:8, :] = True
    assert object_cells(mask, 2).tolist() == [[True, True], [False, False]]


def test_heads_round_trip_and_bad_files(tmp_path):
    heads = DenseHeads()
    path = tmp_path / "heads.pt"
    save_heads(heads, path, {"note": "test"})
    back = load_heads(path)
    for k, v in heads.state_dict().items():
        assert torch.allclose(back.state_dict()[k], v.half().float())
    assert back.meta == {"note": "test"}
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(RelposeError, match="cannot read"):
        load_heads(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(RelposeError, match="not a dense-heads file"):
        load_heads(tmp_path / "other.pt")


def test_tuned_heads_start_as_imagenet_and_round_trip(tmp_path):
    from relpose_cli.model.backbone import EfficientNetLite0
    from relpose_cli.model.dense_votes import tuned_blocks
    from relpose_cli.model.descriptors import taps

    torch.manual_seed(0)
    net = EfficientNetLite0(pretrained=True).eval()
    maps = taps(net, torch.randn(2, 3, 64, 64))
    heads = DenseHeads().eval()
    plain = heads.descriptors(maps)
    heads.tuned = tuned_blocks(net).eval()
    assert torch.allclose(heads.descriptors(maps), plain, atol=1e-5)  # a copy: same at first
    with torch.no_grad():
        for p in heads.tuned.parameters():
            p.add_(0.2 * p.std() * torch.randn_like(p))
    assert not torch.allclose(heads.descriptors(maps), plain, atol=1e-3)  # its own weights
    save_heads(heads, tmp_path / "tuned.pt", {})
    back = load_heads(tmp_path / "tuned.pt")
    assert back.tuned is not None
    assert torch.allclose(back.descriptors(maps), heads.descriptors(maps), atol=2e-2)


def test_bundled_heads_load():
    heads = load_heads()
    assert isinstance(heads, DenseHeads) and not heads.training


def test_table_and_scorer_add_the_votes():
    R = torch.from_numpy(Rotation.from_euler("y", [[0.0], [30.0]], degrees=True).as_matrix())
    model = FakeModel()
    feats = encode_images(model, fake_images(R))
    votes = one_pair(*sphere_matches(R[1].numpy(), n=30))
    votes.weight = 0.5
    grid = healpix_grid(1)
    plain = compute_table(model, feats, level=1)
    table = compute_table(model, feats, level=1, votes=votes)
    extra = votes.terms(torch.tensor([0]), torch.tensor([1]), grid, blur=1.0)[0]
    assert torch.allclose(table.energies[0, 1], plain.energies[0, 1] + extra, atol=1e-3)
    scorer = ModelScorer(model, feats, table, votes)
    Rq = grid[None, :5].double()
    got = scorer.score_pairs([(0, 1)], Rq)
    want = ModelScorer(model, feats).score_pairs([(0, 1)], Rq) + extra[:5].double()
    assert torch.allclose(got, want, atol=1e-3)


def test_eval_crop_intrinsics_and_votes_without_them():
    from relpose_cli.data.co3d import Sequence
    from relpose_cli.eval.evaluate import InMemoryDataset, Views, model_estimator

    K = np.array([[224.0, 0, 112], [0, 224.0, 112], [0, 0, 1]])
    seq = Sequence(name="s", category="c", image_paths=[], R=np.tile(np.eye(3), (2, 1, 1)),
                   t=np.zeros((2, 3)), K=np.stack([K, K]), sizes=np.full((2, 2), 224))
    got = InMemoryDataset("synthetic", [seq], {}).crop_intrinsics(seq, [1], 160)
    assert np.allclose(got[0], [[160.0, 0, 80], [0, 160.0, 80], [0, 0, 1]])
    estimate = model_estimator(FakeModel(), votes=True)
    views = Views(crops=np.zeros((2, 8, 8, 3), np.uint8))
    with pytest.raises(RelposeError, match="intrinsics"):
        estimate(views, "mst")


def test_training_the_heads_resumes_from_its_checkpoint(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    from relpose_cli.synthetic.procedural import procedural_spec
    from relpose_cli.synthetic.render import get_renderer
    from relpose_cli.synthetic.sequences import build_cache

    try:
        get_renderer()
    except Exception as e:  # noqa: BLE001 - no headless GL on this machine
        pytest.skip(f"no renderer: {e}")
    cache = tmp_path / "cache"
    build_cache(cache, n_sequences=2, views_per_seq=3, image_size=64, quiet=True, depth=True,
                objects=[procedural_spec("toy_car", 1), procedural_spec("mug", 2)], realism=0.0)
    script = Path(__file__).resolve().parents[1] / "bench" / "train_dense_heads.py"

    def train(objectness_minutes: float) -> str:
        res = subprocess.run(
            [sys.executable, str(script), str(cache), "--minutes", "0.02", "--tune",
             "--objectness-minutes", str(objectness_minutes), "--pairs", "2",
             "--out", str(tmp_path / "run"), "--bundle", str(tmp_path / "heads.pt")],
            capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        return res.stdout

    assert "resumed" not in train(0.01)
    first = load_heads(tmp_path / "heads.pt").meta
    assert first["descriptor_steps"] > 0 and first["objectness_steps"] > 0
    assert "resumed" in train(0.03)  # the descriptor stage is done: only objectness goes on
    second = load_heads(tmp_path / "heads.pt")
    assert second.tuned is not None and second.meta["tuned"]
    assert second.meta["descriptor_steps"] == first["descriptor_steps"]
    assert second.meta["objectness_steps"] > first["objectness_steps"]
