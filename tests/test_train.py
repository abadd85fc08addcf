"""Training: the loss, candidate sets, a 2-process torchrun smoke run, and resuming."""

import csv
import subprocess
import sys

import numpy as np
import pytest
import torch

from relpose_cli.geometry.rotations import geodesic_distance, random_rotations
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.model.relpose import tiny_model
from relpose_cli.model.weights import load_model, read_checkpoint
from relpose_cli.train.loss import candidate_rotations, nll_loss, shared_negatives
from relpose_cli.train.trainer import TrainStep


def test_candidates_put_ground_truth_first_and_keep_grid_geometry():
    grid = healpix_grid(1)
    R_gt = random_rotations(4, torch.Generator().manual_seed(0))
    full = candidate_rotations(R_gt, grid, k=len(grid))
    assert full.shape == (4, len(grid), 3, 3)
    assert torch.allclose(full[:, 0], R_gt, atol=1e-5)
    # a rigid rotation of the grid keeps every pairwise distance
    d0 = geodesic_distance(grid[0].expand(len(grid), 3, 3), grid)
    d1 = geodesic_distance(full[2, 0].expand(len(grid), 3, 3), full[2])
    assert torch.allclose(d0, d1, atol=1e-3)
    sub = candidate_rotations(R_gt, grid, k=16, generator=torch.Generator().manual_seed(1))
    assert sub.shape == (4, 16, 3, 3) and torch.allclose(sub[:, 0], R_gt, atol=1e-5)


def test_shared_negatives_are_uniform_rotations():
    grid = healpix_grid(2)
    neg = shared_negatives(grid, 20000, torch.Generator().manual_seed(0))
    assert neg.shape == (20000, 3, 3)
    eye = torch.eye(3).expand(20000, 3, 3)
    assert torch.allclose(neg @ neg.transpose(-1, -2), eye, atol=1e-5)
    # Haar measure: every matrix entry has mean 0 and variance 1/3
    assert neg.mean(0).abs().max() < 0.02
    assert torch.allclose(neg.var(0), torch.full((3, 3), 1 / 3), atol=0.02)


@pytest.mark.parametrize("shared", [False, True])
def test_train_step_scores_ground_truth_first(shared):
    """Both negative schemes give (pairs, K) energies whose column 0 is the ground truth."""
    model = tiny_model()
    step = TrainStep(model, shared_negatives=shared)
    trunk = torch.randn(6, 3, 32, 32)
    trunk_acts = model.backbone.trunk(trunk)
    R = random_rotations(6, torch.Generator().manual_seed(2))
    loss, energies = step(trunk_acts, R, 3, 16, healpix_grid(1), torch.Generator().manual_seed(3))
    assert energies.shape == (2 * 3 * 2, 16)
    assert torch.isfinite(loss)
    feats = model.features_from_map(model.backbone.tail(trunk_acts))
    R_10 = R[1] @ R[0].T  # pair (0 -> 1) of the first sequence comes first
    e_gt = model.energies(feats[:1], feats[1:2], R_10[None])
    assert torch.allclose(energies[0, 0], e_gt[0, 0], atol=1e-4)


def test_nll_loss_is_minus_log_softmax_of_first_column():
    e = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    expected = -(torch.log_softmax(e, -1)[:, 0]).mean()
    assert torch.isclose(nll_loss(e), expected)
    assert float(nll_loss(torch.tensor([[0.0] * 8]))) == pytest.approx(np.log(8))


@pytest.fixture
def tiny_cache(tmp_path):
    """A render-cache folder with random content: 8 sequences of 4 views at 32 px."""
    rng = np.random.default_rng(0)
    folder = tmp_path / "cache"
    folder.mkdir()
    R = random_rotations(32, torch.Generator().manual_seed(0)).numpy().reshape(8, 4, 3, 3)
    np.savez_compressed(
        folder / "shard_00000.npz",
        images=rng.integers(0, 255, (8, 4, 32, 32, 3), dtype=np.uint8),
        rotations=R.astype(np.float32),
        categories=np.array(["box"] * 8),
        symmetry=np.array(["none"] * 8),
    )
    return folder


def _train_args(cache, out, steps):
    return [
        "train",
        str(cache),
        "--out",
        str(out),
        "--tiny",
        "--steps",
        str(steps),
        "--batch-sequences",
        "2",
        "--views",
        "3",
        "--candidates",
        "16",
        "--candidates-final",
        "32",
        "--val-data",
        str(cache),
        "--val-every",
        "2",
        "--val-pairs",
        "4",
        "--ckpt-every",
        "2",
        "--threads",
        "1",
        "--quiet",
    ]


def _run(*args: str, launcher: tuple[str, ...] = ()) -> None:
    """Run `python [launcher] -m relpose_cli ARGS` and fail the test with its stderr if it fails."""
    cmd = [sys.executable, *launcher, "-m", "relpose_cli", *args]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]


TORCHRUN_2 = ("-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2")


def test_torchrun_two_processes_then_resume(tiny_cache, tmp_path):
    out = tmp_path / "run"
    _run(*_train_args(tiny_cache, out, 4), launcher=TORCHRUN_2)
    ck = read_checkpoint(out / "last.pt")
    assert ck["extra"]["step"] == 4 and ck["meta"]["world_size"] == 2
    assert (out / "curve.png").stat().st_size > 0
    load_model(out / "last.pt")  # loads strictly as a model

    # resume in one process: continues from step 4 to 6 and appends to the log
    _run(*_train_args(tiny_cache, out, 6), "--resume", str(out / "last.pt"))
    assert read_checkpoint(out / "last.pt")["extra"]["step"] == 6
    steps = [int(r["step"]) for r in csv.DictReader(open(out / "log.csv"))]
    assert max(steps) == 6 and min(steps) <= 4


def test_train_help_documents_every_option():
    from typer.testing import CliRunner

    from relpose_cli.cli.app import app

    res = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    for opt in ("--val-data", "--steps", "--candidates", "--resume", "--time-limit", "--tiny"):
        assert opt in res.output


def test_train_missing_data_is_one_line_error(tmp_path):
    from typer.testing import CliRunner

    from relpose_cli.cli.app import app

    res = CliRunner().invoke(app, ["train", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "not found" in res.output and "Traceback" not in res.output


def test_frame_checkpoints_load_without_frame_and_refuse_it(tmp_path):
    """Checkpoints of the removed frame experiment: frame false is dropped, true is refused."""
    from relpose_cli.config import ModelConfig
    from relpose_cli.errors import RelposeError

    model = tiny_model()
    base = model.config.to_dict()
    assert ModelConfig.from_dict({**base, "frame": False}) == model.config
    with pytest.raises(RelposeError, match="frame energy"):
        ModelConfig.from_dict({**base, "frame": True})


def test_removed_experiment_options_are_gone():
    from typer.testing import CliRunner

    from relpose_cli.cli.app import app

    res = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    for opt in ("--up-weight", "--dense-weight", "lite0-synthetic-frame"):
        assert opt not in res.output


def test_regression_baseline_trains_and_loads(tiny_cache, tmp_path):
    from relpose_cli.model.regression import load_regression

    out = tmp_path / "reg"
    _run(*_train_args(tiny_cache, out, 2), "--model", "regression")
    model = load_regression(out / "last.pt")
    assert model.predict(torch.randn(2, 320), torch.randn(2, 320)).shape == (2, 3, 3)


def test_bf16_autocast_step_keeps_rotations_fp32_and_is_close_to_fp32():
    """Under autocast the network runs in bf16; the loss stays near the fp32 one and backprops."""
    from relpose_cli.config import ModelConfig
    from relpose_cli.model.relpose import RelPoseModel

    torch.manual_seed(0)
    cfg = ModelConfig(image_size=64, spatial_channels=8, hidden=32, warp=True)
    model = RelPoseModel(cfg, pretrained_backbone=False)
    acts = model.backbone.trunk(torch.randn(6, 3, 64, 64)).detach()
    R = random_rotations(6, torch.Generator().manual_seed(2))
    for shared in (True, False):
        step = TrainStep(model, shared_negatives=shared)
        l32, _ = step(acts, R, 3, 16, healpix_grid(1), torch.Generator().manual_seed(3))
        with torch.autocast("cpu", dtype=torch.bfloat16):
            l16, _ = step(acts, R, 3, 16, healpix_grid(1), torch.Generator().manual_seed(3))
        assert torch.isfinite(l16) and abs(l16.item() - l32.item()) < 0.05
        model.zero_grad()
        l16.backward()
        assert model.head.embed_query.weight.grad.abs().sum() > 0


def test_time_limited_bf16_run_validates_at_its_last_step(tmp_path):
    """A run ended by its time limit scores the validation pairs once more at its last step."""
    from relpose_cli.train.data import cache_trunk, load_render_cache
    from relpose_cli.train.trainer import TrainConfig, train

    rng = np.random.default_rng(0)
    folder = tmp_path / "cache"
    folder.mkdir()
    R = random_rotations(32, torch.Generator().manual_seed(0)).numpy().reshape(8, 4, 3, 3)
    np.savez_compressed(folder / "shard_00000.npz",
                        images=rng.integers(0, 255, (8, 4, 32, 32, 3), dtype=np.uint8),
                        rotations=R.astype(np.float32))
    model = tiny_model()
    bank = load_render_cache(folder)
    cache_trunk(bank, model.backbone.trunk, model.image_size)
    cfg = TrainConfig(steps=10**6, batch_sequences=2, views=3, candidates=16, candidates_final=16,
                      val_every=10**6, val_pairs=4, ckpt_every=10**6, time_limit_min=0.02,
                      precision="bf16")
    train(model, bank, bank, tmp_path / "run", cfg)
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    last = read_checkpoint(tmp_path / "run" / "last.pt")
    assert rows[-1]["val_acc30"] != "" and int(rows[-1]["step"]) == last["extra"]["step"] > 0
    best = read_checkpoint(tmp_path / "run" / "best.pt")
    assert best["meta"]["train_config"]["precision"] == "bf16"


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_device_or_fp16_without_cuda_is_one_line_error(tiny_cache, tmp_path):
    from typer.testing import CliRunner

    from relpose_cli.cli.app import app

    for extra, message in ((["--device", "cuda"], "no CUDA device"),
                           (["--precision", "fp16"], "needs a CUDA device")):
        res = CliRunner().invoke(app, _train_args(tiny_cache, tmp_path / "x", 2) + extra)
        assert res.exit_code == 2 and message in res.output and "Traceback" not in res.output
    assert not (tmp_path / "x").exists()
