"""Dense cell labels from depth, their loss (train/dense.py), and a training run that uses them."""

import csv
import subprocess
import sys

import numpy as np
import pytest
import torch

from relpose_cli.errors import RelposeError
from relpose_cli.synthetic.render import Camera
from relpose_cli.train.data import load_render_cache
from relpose_cli.train.dense import cell_counts, cell_loss

S, F, Z = 160, 200.0, 2.0


def _plane_view(shift_px: float = 0.0) -> tuple[np.ndarray, Camera]:
    """A wall filling a 160-px crop at depth Z, seen by a camera moved sideways so the picture
    moves `shift_px` pixels to the left."""
    t = np.array([-shift_px * Z / F, 0.0, 0.0])
    return np.full((S, S), Z, np.float32), Camera(np.eye(3), t, F, F, S / 2, S / 2, S, S)


def test_the_same_view_twice_sees_each_cell_in_itself():
    (d0, c0), (d1, c1) = _plane_view(), _plane_view()
    counts = cell_counts(np.stack([d0, d1]), [c0, c1], cells=5)
    assert counts.shape == (2, 2, 25, 25)
    assert (counts[0, 0] == 0).all() and (counts[1, 1] == 0).all()
    assert np.array_equal(counts[0, 1], 16 * np.eye(25, dtype=np.uint8))  # 4 x 4 points a cell


def test_a_one_cell_shift_moves_every_label_one_column_and_drops_the_first():
    (d0, c0), (d1, c1) = _plane_view(), _plane_view(shift_px=32.0)
    counts = cell_counts(np.stack([d0, d1]), [c0, c1], cells=5)[0, 1]
    for m in range(25):
        row, col = divmod(m, 5)
        if col == 0:
            assert counts[m].sum() == 0  # lands left of the crop: not seen
        else:
            assert counts[m, row * 5 + col - 1] == 16 and counts[m].sum() == 16


def test_cell_loss_prefers_maps_that_agree_with_the_labels():
    g = torch.Generator().manual_seed(0)
    maps_i = torch.nn.functional.normalize(torch.randn(2, 8, 25, generator=g), dim=1)
    perm = torch.randperm(25, generator=g)
    counts = torch.zeros(2, 25, 25)
    counts[:, torch.arange(25), perm] = 3.0  # cell m of i is seen in cell perm[m] of j
    agree = torch.zeros_like(maps_i)
    agree[:, :, perm] = maps_i  # j's cell perm[m] looks like i's cell m
    other = torch.nn.functional.normalize(torch.randn(2, 8, 25, generator=g), dim=1)
    assert float(cell_loss(maps_i, agree, counts)) < float(cell_loss(maps_i, other, counts))
    zero = cell_loss(maps_i.requires_grad_(True), other, torch.zeros(2, 25, 25))
    assert float(zero.detach()) == 0.0
    zero.backward()  # no labels: still a graph, so a training step can add it


def test_dense_labels_need_depth(tmp_path):
    folder = tmp_path / "plain"
    folder.mkdir()
    np.savez_compressed(folder / "shard_00000.npz",
                        images=np.zeros((1, 2, 32, 32, 3), np.uint8),
                        rotations=np.tile(np.eye(3, dtype=np.float32), (1, 2, 1, 1)))
    assert load_render_cache(folder).cells is None
    with pytest.raises(RelposeError, match="--depth"):
        load_render_cache(folder, cells=5)


def _train(cache, out, steps, *extra):
    cmd = [sys.executable, "-m", "relpose_cli", "train", str(cache), "--out", str(out), "--tiny",
           "--steps", str(steps), "--batch-sequences", "2", "--views", "3", "--candidates", "16",
           "--candidates-final", "32", "--val-data", str(cache), "--val-every", "2",
           "--val-pairs", "4", "--ckpt-every", "2", "--threads", "1", "--quiet",
           "--dense-weight", "1", *extra]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]


def test_a_rendered_depth_cache_trains_with_the_dense_loss_and_resumes(tmp_path):
    from relpose_cli.model.weights import read_checkpoint
    from relpose_cli.synthetic.procedural import procedural_spec
    from relpose_cli.synthetic.render import get_renderer
    from relpose_cli.synthetic.sequences import build_cache

    try:
        get_renderer()
    except Exception as e:  # noqa: BLE001 - no headless GL on this machine
        pytest.skip(f"no renderer: {e}")
    objs = [procedural_spec("toy_car", 1), procedural_spec("mug", 2)]
    cache = tmp_path / "cache"
    build_cache(cache, n_sequences=2, views_per_seq=3, image_size=64, objects=objs, quiet=True,
                depth=True, realism=0.0)
    bank = load_render_cache(cache, cells=2)
    assert bank.cells.shape == (6, 3, 4, 4) and bank.view.tolist() == [0, 1, 2, 0, 1, 2]
    assert bank.cells[:, [1, 2]].sum() > 0 and bank.cells[[0, 3], 0].sum() == 0

    out = tmp_path / "run"
    _train(cache, out, 2)
    _train(cache, out, 4, "--resume", str(out / "last.pt"))
    assert read_checkpoint(out / "last.pt")["extra"]["step"] == 4
    assert read_checkpoint(out / "last.pt")["meta"]["train_config"]["dense_weight"] == 1.0
    assert max(int(r["step"]) for r in csv.DictReader(open(out / "log.csv"))) == 4
