"""The bundled sample photo sets carry consistent ground truth (cameras_gt.json, bboxes.json)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

ROOT = Path(__file__).resolve().parents[1] / "sample_images"
SETS = sorted(p for p in ROOT.glob("*") if (p / "cameras_gt.json").exists())


def test_there_are_sample_sets() -> None:
    assert len(SETS) >= 2
    total = sum(f.stat().st_size for f in ROOT.rglob("*") if f.is_file())
    assert total < 2_000_000


@pytest.mark.parametrize("folder", SETS, ids=lambda p: p.name)
def test_cameras_gt_consistent(folder: Path) -> None:
    gt = json.loads((folder / "cameras_gt.json").read_text())
    boxes = json.loads((folder / "bboxes.json").read_text())
    assert gt["convention"] == "opencv world-to-camera: x_cam = R @ X_world + t"
    frames = gt["frames"]
    assert 8 <= len(frames) <= 12
    images = sorted(p.name for p in (folder / "images").glob("*.jpg"))
    assert sorted(Path(f["file"]).name for f in frames) == images == sorted(boxes)
    for f in frames:
        path = folder / f["file"]
        with Image.open(path) as im:
            assert im.size == (f["width"], f["height"])
        K, R, t = np.array(f["K"]), np.array(f["R"]), np.array(f["t"])
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-6 and abs(np.linalg.det(R) - 1) < 1e-6
        x = K @ (R @ np.zeros(3) + t)  # the object centre (world origin)
        u, v = x[:2] / x[2]
        x1, y1, x2, y2 = boxes[path.name]
        assert x1 < u < x2 and y1 < v < y2
        assert 0 <= x1 < x2 <= f["width"] and 0 <= y1 < y2 <= f["height"]


REFERENCE = Path(__file__).resolve().parent / "data" / "sample_cameras.json"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mug", "robot", "toy_car"])
def test_solve_gives_the_recorded_cameras(tmp_path: Path, name: str) -> None:
    """`relpose solve` with its defaults gives the cameras recorded before the package was
    refactored (tests/data/sample_cameras.json, commit 35b1f8e): a refactor must not move them.
    The tolerance only absorbs last-bit differences of floating-point libraries."""
    from typer.testing import CliRunner

    from relpose_cli.cli.app import app

    out = tmp_path / "cams.json"
    res = CliRunner().invoke(app, ["solve", str(ROOT / name), "--out", str(out), "-q"])
    assert res.exit_code == 0, res.output
    got = json.loads(out.read_text())["images"]
    want = json.loads(REFERENCE.read_text())["sets"][name]
    assert [g["name"] for g in got] == [w["name"] for w in want]
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g["R_cam_from_world"], w["R_cam_from_world"], atol=1e-7)
        np.testing.assert_allclose(g["t"], w["t"], atol=1e-9)
        np.testing.assert_allclose(g["focal"], w["focal"], rtol=1e-9)
