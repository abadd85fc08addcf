"""The README's main job with the bundled model: solve a sample set, then export it."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.model.weights import BUNDLED

SAMPLE = Path(__file__).resolve().parent.parent / "sample_images" / "robot"
runner = CliRunner()


@pytest.mark.skipif(not BUNDLED.is_file(), reason="no bundled model in this checkout")
def test_solve_sample_set_with_bundled_model_then_export(tmp_path):
    out = tmp_path / "cams.json"
    res = runner.invoke(app, ["solve", str(SAMPLE), "--out", str(out), "--ply",
                              str(tmp_path / "cams.ply")])
    assert res.exit_code == 0, res.output
    assert "Acc@15" in res.output  # the sample set carries cameras_gt.json
    doc = json.loads(out.read_text())
    assert doc["format"] == "relpose.cameras/2"
    names = sorted(p.name for p in (SAMPLE / "images").iterdir())
    assert [im["name"] for im in doc["images"]] == names
    assert doc["model"]["name"] == BUNDLED.name
    for im in doc["images"]:
        R = np.asarray(im["R_cam_from_world"])
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0

    res = runner.invoke(app, ["export", str(out), "--to", "colmap", "--out",
                              str(tmp_path / "sparse")])
    assert res.exit_code == 0, res.output
    pycolmap = pytest.importorskip("pycolmap")
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    assert rec.num_images() == len(names)
    by_name = {im["name"]: im for im in doc["images"]}
    for image in rec.images.values():
        pose = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        M = np.asarray(pose.matrix())
        assert np.allclose(M[:, :3], by_name[image.name]["R_cam_from_world"], atol=1e-6)
        assert np.allclose(M[:, 3], by_name[image.name]["t"], atol=1e-6)
