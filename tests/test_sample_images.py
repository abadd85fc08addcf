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
