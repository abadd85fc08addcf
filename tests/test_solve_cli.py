"""`relpose solve` end to end with a tiny random model (fast; checks wiring, files and errors)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.geometry.rotations import random_rotations

runner = CliRunner()


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from relpose_cli.model.relpose import tiny_model
    from relpose_cli.model.weights import save_checkpoint

    path = tmp_path_factory.mktemp("w") / "tiny.pt"
    save_checkpoint(tiny_model(), path)
    return path


def make_folder(root, n=4, gt=True, sub="images"):
    folder = root / sub if sub else root
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    R = random_rotations(n).double().numpy()
    frames = []
    for k in range(n):
        img = (rng.random((40, 48, 3)) * 255).astype(np.uint8)
        Image.fromarray(img).save(folder / f"im{k}.png")
        K = [[50.0, 0, 24], [0, 50.0, 20], [0, 0, 1]]
        frames.append({"file": f"{sub}/im{k}.png" if sub else f"im{k}.png", "width": 48,
                       "height": 40, "K": K, "R": R[k].tolist(), "t": [0, 0, 1]})
    if gt:
        doc = {"convention": "opencv world-to-camera: x_cam = R @ X_world + t", "frames": frames}
        (root / "cameras_gt.json").write_text(json.dumps(doc))
    return root


def test_solve_writes_all_outputs(tmp_path, weights):
    root = make_folder(tmp_path / "set")
    out = tmp_path / "cams.json"
    res = runner.invoke(app, [
        "solve", str(root), "--out", str(out), "--weights", str(weights), "--colmap",
        str(tmp_path / "colmap"), "--ply", str(tmp_path / "cams.ply"), "--iterations", "2",
        "--grid-level", "2", "--distance", "2.5",
    ])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert [im["name"] for im in doc["images"]] == [f"im{k}.png" for k in range(4)]
    assert np.allclose(doc["images"][0]["R_cam_from_world"], np.eye(3), atol=1e-9)
    assert doc["images"][1]["t"] == [0.0, 0.0, 2.5]
    assert all(0.0 <= im["confidence"] <= 1.0 for im in doc["images"])
    assert doc["solver"]["method"] == "coordinate-ascent"
    assert doc["solver"]["geometry"] == "auto"  # the default; noise images give no factors
    assert doc["model"]["name"] == "tiny.pt" and len(doc["model"]["sha256"]) == 64
    assert (tmp_path / "colmap" / "images.txt").is_file()
    assert (tmp_path / "cams.ply").is_file()
    assert "Acc@15" in res.output and "yaw" in res.output
    assert "camera 0 = I" in res.output.replace("\n", " ")


def test_register_keeps_old_cameras(tmp_path, weights):
    root = make_folder(tmp_path / "set", n=4, gt=False, sub="")
    first = tmp_path / "three.json"
    # Solve three images, then add the fourth with the first three fixed.
    three = tmp_path / "three"
    three.mkdir()
    for k in range(3):
        (three / f"im{k}.png").write_bytes((root / f"im{k}.png").read_bytes())
    args = ["--weights", str(weights), "--quiet", "--grid-level", "2"]
    res = runner.invoke(app, ["solve", str(three), "--out", str(first), "--method", "mst", *args])
    assert res.exit_code == 0, res.output
    out = tmp_path / "four.json"
    res = runner.invoke(app, ["solve", str(root), "--out", str(out), "--register", str(first),
                              *args[:3]])
    assert res.exit_code == 0, res.output
    old = json.loads(first.read_text())["images"]
    new = json.loads(out.read_text())["images"]
    assert len(new) == 4
    for a, b in zip(old, new[:3], strict=False):
        assert a["name"] == b["name"] and a["R_cam_from_world"] == b["R_cam_from_world"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--method", "bogus"], "unknown --method"),
        (["--iterations", "0"], "--iterations"),
        (["--distance", "-1"], "--distance"),
        (["--focal", "0"], "--focal"),
    ],
)
def test_bad_options_fail_cleanly(tmp_path, weights, extra, message):
    root = make_folder(tmp_path / "set", n=2, gt=False)
    out = tmp_path / "cams.json"
    res = runner.invoke(app, ["solve", str(root), "--out", str(out), "--weights", str(weights),
                              *extra])
    assert res.exit_code == 2
    assert message in res.output and "Traceback" not in res.output
    assert not out.exists()


def test_bad_inputs_fail_cleanly(tmp_path, weights, monkeypatch):
    out = tmp_path / "cams.json"
    res = runner.invoke(app, ["solve", str(tmp_path / "nope"), "--out", str(out)])
    assert res.exit_code == 2 and "not found" in res.output
    root = make_folder(tmp_path / "set", n=2, gt=False)
    res = runner.invoke(app, ["solve", str(root), "--out", str(tmp_path / "no" / "c.json"),
                              "--weights", str(weights)])
    assert res.exit_code == 2 and "does not exist" in res.output
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    res = runner.invoke(app, ["solve", str(root), "--out", str(out), "--weights", str(bad)])
    assert res.exit_code == 2 and "checkpoint" in res.output
    assert not out.exists()
    assert list(tmp_path.glob(".*.tmp")) == []

    from relpose_cli import api

    started = []
    monkeypatch.setattr(api, "_reconstruction", lambda *a: started.append(a))
    res = runner.invoke(app, ["solve", str(root), "--out", str(out), "--weights",
                              str(tmp_path / "missing.pt")])
    assert res.exit_code == 2 and "checkpoint not found" in res.output
    res = runner.invoke(app, ["solve", str(root), "--out", str(out), "--weights", str(bad)])
    assert res.exit_code == 2 and "not a valid PyTorch file" in res.output
    assert started == []  # both caught before the reconstruction starts


def test_solve_names_its_front_end_or_refuses_an_unknown_one(tmp_path):
    from relpose_cli.inference.options import SolveOptions

    assert SolveOptions(frontend="off").validate().geometry_frontend() is None
    mug = Path(__file__).resolve().parents[1] / "sample_images" / "mug"
    res = runner.invoke(app, ["solve", str(mug), "--out", str(tmp_path / "c.json"),
                              "--frontend", "superglue"])
    assert res.exit_code == 2 and "unknown --frontend 'superglue'" in res.output
    assert not (tmp_path / "c.json").exists()
