"""The Python API (`relpose_cli.api`): each function works on real files, and the CLI calls it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from relpose_cli import api
from relpose_cli.cli.app import app
from relpose_cli.errors import RelposeError
from relpose_cli.export.colmap import read_colmap
from relpose_cli.inference.options import SolveOptions

SAMPLE = Path(__file__).resolve().parents[1] / "sample_images" / "robot"
FAST = SolveOptions(geometry="off", iterations=2, grid_level=2)


def test_solve_returns_the_cameras_the_cli_writes(tmp_path):
    sol = api.solve(SAMPLE, FAST)
    names = sorted(p.name for p in (SAMPLE / "images").glob("*.jpg"))
    assert sol.cameras.names == names and sol.cameras.R.shape == (len(names), 3, 3)
    assert np.allclose(sol.cameras.R[0], np.eye(3))
    assert set(sol.accuracy) == {15.0, 30.0}  # the folder has cameras_gt.json
    assert sol.focal_source == "default" and sol.reconstruction is None
    out = tmp_path / "cams.json"
    res = CliRunner().invoke(app, ["solve", str(SAMPLE), "--out", str(out), "-q",
                                   "--geometry", "off", "--iterations", "2", "--grid-level", "2"])
    assert res.exit_code == 0, res.output
    written = json.loads(out.read_text())["images"]
    assert np.array_equal(np.array([im["R_cam_from_world"] for im in written]), sol.cameras.R)


def test_solve_rejects_bad_settings_before_reading_photos(tmp_path):
    with pytest.raises(RelposeError, match="--method"):
        api.solve(tmp_path / "missing", SolveOptions(method="bogus"))
    with pytest.raises(RelposeError, match="--distance"):
        api.solve(SAMPLE, FAST, distance=-1.0)


def test_pairwise_gives_a_normalised_distribution_and_scores_queries():
    images = sorted((SAMPLE / "images").glob("*.jpg"))
    res = api.pairwise(images[0], images[1], samples=2000, rotations=np.eye(3)[None])
    assert res.distribution.rotations.shape == (2000, 3, 3)
    assert abs(float(res.distribution.probs.sum()) - 1) < 1e-4
    assert res.crops[0].shape == res.crops[1].shape and res.crops[0].dtype == np.uint8
    assert len(res.query) == 1 and np.isfinite(res.query[0]["log_prob"])


def test_export_writes_what_the_readers_read_back(tmp_path):
    cams = api.solve(SAMPLE, FAST).cameras
    folder = api.export(cams, "colmap", tmp_path / "sparse")
    back = read_colmap(folder)
    assert back.names == cams.names and np.allclose(back.R, cams.R, atol=1e-9)
    assert api.export(cams, "ply", tmp_path / "c.ply").stat().st_size > 0
    with pytest.raises(RelposeError, match="unknown export"):
        api.export(cams, "obj", tmp_path / "c.obj")


def test_the_commands_call_the_api(tmp_path, monkeypatch):
    calls = []

    def spy(name):
        def fail(*args, **kwargs):
            calls.append(name)
            raise RelposeError(f"{name} reached")
        return fail

    monkeypatch.setattr(api, "solve", spy("solve"))
    monkeypatch.setattr(api, "pairwise", spy("pairwise"))
    monkeypatch.setattr(api, "export", spy("export"))
    runner = CliRunner()
    res = runner.invoke(app, ["solve", str(SAMPLE), "--out", str(tmp_path / "c.json")])
    assert res.exit_code == 2 and "solve reached" in res.output
    images = sorted((SAMPLE / "images").glob("*.jpg"))
    res = runner.invoke(app, ["pairwise", str(images[0]), str(images[1])])
    assert res.exit_code == 2 and "pairwise reached" in res.output
    cams = tmp_path / "cams.json"
    from relpose_cli.export.json_io import write_cameras
    from relpose_cli.geometry.cameras import Cameras

    write_cameras(Cameras.object_facing(["a.jpg", "b.jpg"], np.eye(3)[None].repeat(2, 0),
                                        [64, 64], [48, 48]), cams)
    res = runner.invoke(app, ["export", str(cams), "--to", "ply", "--out",
                              str(tmp_path / "c.ply")])
    assert res.exit_code == 2 and "export reached" in res.output
    assert calls == ["solve", "pairwise", "export"]
