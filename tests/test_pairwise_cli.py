"""`relpose pairwise` end to end with a tiny checkpoint on the sample images."""

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.model.relpose import tiny_model
from relpose_cli.model.weights import save_checkpoint

SAMPLES = Path(__file__).resolve().parent.parent / "sample_images" / "mug" / "images"
runner = CliRunner()


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    return save_checkpoint(tiny_model(), tmp_path_factory.mktemp("w") / "tiny.pt")


def _two_images() -> tuple[Path, Path]:
    imgs = sorted(SAMPLES.glob("*.jpg"))
    return imgs[0], imgs[3]


def test_pairwise_json_plot_and_rotations(tmp_path, weights):
    a, b = _two_images()
    rots = np.stack([np.eye(3), np.diag([1.0, -1.0, -1.0])])
    np.save(tmp_path / "r.npy", rots)
    np.save(tmp_path / "gt.npy", np.eye(3))
    out, plot = tmp_path / "out.json", tmp_path / "out.png"
    res = runner.invoke(
        app,
        [
            "pairwise",
            str(a),
            str(b),
            "--weights",
            str(weights),
            "--samples",
            "2000",
            "--json",
            str(out),
            "--plot",
            str(plot),
            "--rotations",
            str(tmp_path / "r.npy"),
            "--gt",
            str(tmp_path / "gt.npy"),
        ],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert data["convention"] == "R_2_from_1, OpenCV"
    assert abs(data["probability_sum"] - 1.0) < 1e-4
    assert 1 <= len(data["modes"]) <= 5
    R = np.asarray(data["modes"][0]["R_2_from_1"])
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert len(data["rotations"]) == 2 and all("log_prob" in r for r in data["rotations"])
    assert data["entropy"] > 0
    with Image.open(plot) as im:
        assert im.size[0] > 100


@pytest.mark.parametrize(
    "case",
    ["missing", "not_image", "same", "bad_weights", "bad_rotations", "bad_box", "box_outside"],
)
def test_pairwise_bad_input(tmp_path, weights, case):
    a, b = _two_images()
    args = [str(a), str(b), "--weights", str(weights), "--samples", "100"]
    if case == "missing":
        args[1] = str(tmp_path / "nope.jpg")
    elif case == "not_image":
        (tmp_path / "x.jpg").write_text("hello")
        args[1] = str(tmp_path / "x.jpg")
    elif case == "same":
        args[1] = args[0]
    elif case == "bad_weights":
        (tmp_path / "w.pt").write_bytes(b"\x00garbage")
        args[3] = str(tmp_path / "w.pt")
    elif case == "bad_box":
        args += ["--box1", "1,2,3"]
    elif case == "box_outside":
        args += ["--box2", "5000,5000,6000,6000"]
    elif case == "bad_rotations":
        np.save(tmp_path / "r.npy", np.ones((2, 3)))
        args += ["--rotations", str(tmp_path / "r.npy")]
    out = tmp_path / "out.json"
    res = runner.invoke(app, ["pairwise", *args, "--json", str(out)])
    assert res.exit_code == 2
    assert "Traceback" not in res.output and "error:" in res.output
    assert not out.exists()
    assert not list(tmp_path.glob(".out.json*"))
