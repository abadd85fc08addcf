"""pycolmap's reconstruction wired into `relpose solve --geometry`, the focal and the eval methods.

The reconstruction itself is tested on renders in test_colmap_engine.py; here it is replaced by a
fake that "registers" known cameras, so the wiring is checked exactly and fast.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.eval.metrics import relative_rotation_errors
from relpose_cli.export.json_io import read_cameras
from relpose_cli.geometry.rotations import random_rotations
from relpose_cli.inference import colmap_engine
from relpose_cli.inference import pipeline as pl
from relpose_cli.inference.colmap_engine import Reconstruction
from relpose_cli.inference.geometry_only import colmap_only_rotations
from relpose_cli.inference.options import SolveOptions

runner = CliRunner()
SMALL = SolveOptions(grid_level=2, coarse_level=1, top_cells=8)  # small tables keep tests fast
GT_CONVENTION = "opencv world-to-camera: x_cam = R @ X_world + t"
TRUTH = random_rotations(4, torch.Generator().manual_seed(7), torch.float64).numpy()


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def model():
    from relpose_cli.model.relpose import tiny_model

    return tiny_model(32).eval()


@pytest.fixture(scope="module")
def weights(tmp_path_factory, model):
    from relpose_cli.model.weights import save_checkpoint

    return save_checkpoint(model, tmp_path_factory.mktemp("w") / "tiny.pt")


def _images(n: int = 4, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, 32, 32, generator=gen)


def _folder(root, n: int = 4, exif_focal35: int | None = None):
    """n random 40×30 photos with ground-truth cameras TRUTH[:n] (focal 420)."""
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    frames = []
    for k in range(n):
        im = Image.fromarray(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8))
        if exif_focal35 is None:
            im.save(root / "images" / f"v{k}.png")
            name = f"v{k}.png"
        else:
            exif = Image.Exif()
            exif.get_ifd(0x8769)[41989] = exif_focal35  # FocalLengthIn35mmFilm
            name = f"v{k}.jpg"
            im.save(root / "images" / name, exif=exif)
        K = [[420.0, 0, 20], [0, 420.0, 15], [0, 0, 1]]
        frames.append({"file": f"images/{name}", "width": 40, "height": 30, "K": K,
                       "R": TRUTH[k].tolist(), "t": [0, 0, 3]})
    (root / "cameras_gt.json").write_text(json.dumps({"convention": GT_CONVENTION,
                                                      "frames": frames}))
    return root


@pytest.fixture
def fake_colmap(monkeypatch):
    """reconstruct() registering images 0..2 of TRUTH in a rotated world frame, focal 48."""
    calls = []
    world = random_rotations(1, torch.Generator().manual_seed(3), torch.float64).numpy()[0]

    def fake(paths, sizes, boxes=None, orientations=None, mapper="global", seed=0, **kw):
        calls.append({"paths": list(paths), "boxes": boxes, **kw})
        return Reconstruction({k: TRUTH[k] @ world for k in range(min(3, len(paths)))}, 48.0)

    monkeypatch.setattr(colmap_engine, "reconstruct", fake)
    return calls


# ------------------------------------------------------------------------------ pipeline


def test_hybrid_with_too_few_registered_is_the_learned_solve_for_any_method(model):
    images = _images()
    recon = Reconstruction({0: TRUTH[0]}, 500.0)  # one camera: no relative rotation to keep
    with torch.no_grad():
        for method in ("mst", "coordinate-ascent"):
            opts = replace(SMALL, method=method, seed=2)
            learned = pl.estimate_rotations(model, images, opts)
            hybrid = pl.colmap_hybrid_rotations(model, images, recon, opts)
            assert torch.equal(learned.rotations, hybrid.rotations)
            assert torch.equal(learned.confidence, hybrid.confidence)
            assert not hybrid.settings["colmap_used"] and hybrid.settings["method"] == method


def test_two_registered_cameras_keep_their_relative_rotation(model):
    images = _images()
    recon = Reconstruction({1: TRUTH[1], 2: TRUTH[2]}, 500.0)
    with torch.no_grad():
        res = pl.colmap_hybrid_rotations(model, images, recon, SMALL)
    assert res.settings["colmap_used"] and res.settings["new"] == [0, 3]
    assert relative_rotation_errors(res.rotations[1:3], TRUTH[1:3]).max() < 1e-6


def test_hybrid_keeps_the_registered_cameras_and_places_the_rest(model):
    images = _images()
    recon = Reconstruction({k: TRUTH[k] for k in range(3)}, 500.0, weak=[2])
    with torch.no_grad():
        res = pl.colmap_hybrid_rotations(model, images, recon, SMALL)
    assert res.settings["colmap_used"] and res.settings["new"] == [3]
    assert res.settings["colmap_registered"] == 3 and res.settings["colmap_weak"] == 1
    assert relative_rotation_errors(res.rotations[:3], TRUTH[:3]).max() < 1e-6
    assert torch.allclose(res.rotations[0], torch.eye(3, dtype=res.rotations.dtype))

def test_hybrid_with_every_image_registered_is_colmaps_cameras_without_a_learned_solve(
        model, monkeypatch):
    images = _images()
    recon = Reconstruction({k: TRUTH[k] for k in range(4)}, 500.0)

    def no_solve(*args, **kwargs):
        raise AssertionError("the learned solve ran although every image is registered")

    monkeypatch.setattr(pl, "solve_on", no_solve)
    with torch.no_grad():
        res = pl.colmap_hybrid_rotations(model, images, recon, SMALL)
    assert res.settings["colmap_used"] and res.settings["new"] == []
    assert res.settings["method"] == "coordinate-ascent"
    assert relative_rotation_errors(res.rotations, TRUTH[:4]).max() < 1e-6
    assert res.confidence.shape == (4,)



def test_geometry_only_gauges_on_the_first_registered_camera(caplog):
    recon = Reconstruction({1: TRUTH[1], 3: TRUTH[3]}, None)
    with caplog.at_level("WARNING", logger="relpose"):
        res = colmap_only_rotations(recon, 4)
    R = res.rotations
    assert np.allclose(R[1], np.eye(3)) and np.allclose(R[3], TRUTH[3] @ TRUTH[1].T)
    assert np.allclose(R[0], np.eye(3)) and np.allclose(R[2], np.eye(3))
    assert res.confidence.tolist() == [0.0, 1.0, 0.0, 1.0]
    assert res.settings["colmap_registered"] == 2
    assert "registered 2 of 4 images" in caplog.text


# --------------------------------------------------------------------------- relpose solve


@pytest.mark.parametrize("mode", ["off", "auto", "only"])
def test_solve_geometry_modes(tmp_path, weights, fake_colmap, mode):
    root = _folder(tmp_path / "set")
    out = tmp_path / "cams.json"
    res = runner.invoke(app, [
        "solve", str(root), "--out", str(out), "--weights", str(weights), "--iterations", "2",
        "--grid-level", "2", "--geometry", mode, "--box", "whole",
    ])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    solver = doc["solver"]
    assert len(fake_colmap) == (0 if mode == "off" else 1)
    cams = read_cameras(out)
    focals = set(cams.focal.tolist())
    registered = relative_rotation_errors(cams.R[:3], TRUTH[:3]).max()
    if mode == "off":
        assert solver["geometry"] == "off" and solver["focal_source"] == "default"
        assert "COLMAP reconstruction" not in res.output
    else:
        assert registered < 1e-4  # COLMAP's cameras are kept as they are
        assert solver["geometry"] == mode and solver["colmap_registered"] == 3
        assert solver["focal_source"] == "colmap" and focals == {48.0}
        assert "focal: 48.0 px (COLMAP self-calibration)" in res.output
    if mode == "only":
        assert doc["model"] is None and cams.confidence[3] == 0.0
    else:
        assert doc["model"]["name"] == "tiny.pt"


def test_solve_focal_option_wins_and_is_passed_on(tmp_path, weights, fake_colmap):
    root = _folder(tmp_path / "set")
    out = tmp_path / "cams.json"
    res = runner.invoke(app, ["solve", str(root), "--out", str(out), "--weights", str(weights),
                              "--iterations", "1", "--grid-level", "2", "--focal", "77"])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["solver"]["focal_source"] == "option"
    assert set(read_cameras(out).focal.tolist()) == {77.0}
    assert np.allclose(fake_colmap[0]["focal"], 77.0)
    assert "focal: 77.0 px (--focal)" in res.output


def test_solve_uses_exif_focal(tmp_path, weights, fake_colmap):
    root = _folder(tmp_path / "set", exif_focal35=28)
    out = tmp_path / "cams.json"
    res = runner.invoke(app, ["solve", str(root), "--out", str(out), "--weights", str(weights),
                              "--iterations", "1", "--grid-level", "2", "-q"])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    want = 28 * 50 / math.hypot(36, 24)
    assert doc["solver"]["focal_source"] == "exif"
    assert np.allclose(read_cameras(out).focal, want)
    assert np.allclose(fake_colmap[0]["focal"], want)


def test_solve_without_registration_keeps_the_default_focal(tmp_path, weights, monkeypatch):
    monkeypatch.setattr(colmap_engine, "reconstruct", lambda *a, **k: Reconstruction())
    root = _folder(tmp_path / "set")
    out = tmp_path / "cams.json"
    res = runner.invoke(app, ["solve", str(root), "--out", str(out), "--weights", str(weights),
                              "--iterations", "1", "--grid-level", "2"])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    assert doc["solver"]["focal_source"] == "default" and not doc["solver"]["colmap_used"]
    assert "default 60° field of view" in res.output


def test_written_focal_falls_back_to_the_check_mappers_bundle_adjustment(tmp_path):
    """Fewer than MIN_REGISTERED cameras and no calibrated focal: the calibration's check
    mapper's focal is written when it is plausible, else the default field of view."""
    from relpose_cli.api import final_focal as _final_focal
    from relpose_cli.data.folder import load_photo_set

    ps = load_photo_set(_folder(tmp_path / "set", 3))
    longest = max(max(s) for s in ps.sizes)
    few = {0: np.eye(3)}
    f, source = _final_focal(ps, Reconstruction(few, 9.0, bundle_adjusted_focal=1.3 * longest),
                             None, "default")
    assert source == "colmap" and np.allclose(f, 1.3 * longest)
    both = Reconstruction(few, None, calibrated_focal=1.1 * longest,
                          bundle_adjusted_focal=1.3 * longest)
    assert np.allclose(_final_focal(ps, both, None, "default")[0], 1.1 * longest)
    absurd = Reconstruction(few, None, bundle_adjusted_focal=30 * longest)
    assert _final_focal(ps, absurd, None, "default") == (None, "default")


def test_known_focal_from_option_exif_or_nothing(tmp_path):
    from relpose_cli.api import known_focal
    from relpose_cli.data.folder import load_photo_set

    ps = load_photo_set(_folder(tmp_path / "exif", 2, exif_focal35=28))
    f, source = known_focal(ps, None)
    assert source == "exif" and np.allclose(f, 28 * 50 / math.hypot(36, 24))
    assert known_focal(ps, 77.0)[1] == "option"
    assert known_focal(load_photo_set(_folder(tmp_path / "png", 2)), None) == (None, "default")


def test_solve_geometry_bad_options(tmp_path, weights):
    root = _folder(tmp_path / "set")
    out = tmp_path / "cams.json"
    base = ["solve", str(root), "--out", str(out), "--weights", str(weights)]
    res = runner.invoke(app, [*base, "--geometry", "maybe"])
    assert res.exit_code == 2 and "--geometry must be one of" in res.output
    res = runner.invoke(app, [*base, "--geometry", "only", "--register", str(out)])
    assert res.exit_code == 2 and "--register" in res.output
    assert "Traceback" not in res.output and not out.exists()


def test_solve_accepts_the_experimental_name_colmap(tmp_path, weights, fake_colmap):
    root = _folder(tmp_path / "set")
    out = tmp_path / "cams.json"
    res = runner.invoke(app, ["solve", str(root), "--out", str(out), "--weights", str(weights),
                              "--iterations", "1", "--grid-level", "2", "--geometry", "colmap",
                              "-q"])
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["solver"]["geometry"] == "auto"


# ------------------------------------------------------------------------------ relpose eval


def test_eval_hybrid_and_geometry_only_on_a_folder(tmp_path, weights, fake_colmap):
    _folder(tmp_path / "photos" / "set")
    out = tmp_path / "res.json"
    res = runner.invoke(app, [
        "eval", "--dataset", "folder", "--root", str(tmp_path / "photos"), "--n", "3",
        "--method", "mst,hybrid,geometry-only", "--weights", str(weights), "--image-size", "32",
        "--iterations", "1", "--samples", "0", "-q", "--out", str(out),
    ])
    assert res.exit_code == 0, res.output
    rows = {r["method"]: r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {"mst", "hybrid", "geometry-only"}
    # the fake registers the first 3 frames of what it is given: all 3 sampled frames
    assert rows["geometry-only"]["acc15"] == 1.0 and rows["hybrid"]["acc15"] == 1.0
    assert len(fake_colmap) == 2 and all(len(c["paths"]) == 3 for c in fake_colmap)


def test_eval_geometry_only_needs_no_model_on_synthetic(tmp_path, monkeypatch, fake_colmap):
    from relpose_cli.cli import eval_cmd

    loaded = []
    monkeypatch.setattr(eval_cmd, "_load_models", lambda m, *a: loaded.append(m) or (None, None))
    out = tmp_path / "syn.json"
    res = runner.invoke(app, [
        "eval", "--dataset", "synthetic", "--objects", "1", "--views", "3", "--n", "3",
        "--image-size", "96", "--method", "geometry-only", "--iterations", "1", "-q",
        "--out", str(out),
    ])
    assert res.exit_code == 0, res.output
    rows = json.loads(out.read_text())["rows"]
    assert {r["method"] for r in rows} == {"geometry-only"} and len(rows) == 2  # seen, unseen
    assert all("acc15" in r and "acc30" in r for r in rows)


def test_load_models_skips_the_network_for_geometry_only(monkeypatch):
    from relpose_cli.cli import eval_cmd
    from relpose_cli.model import weights as w

    monkeypatch.setattr(w, "load_model", lambda path=None: "net")
    assert eval_cmd._load_models(("geometry-only",), None, None) == (None, None)
    assert eval_cmd._load_models(("hybrid",), None, None) == ("net", None)


def _imports_torch(code: str) -> bool:
    """Whether running `code` in a fresh interpreter leaves torch imported."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", "import sys\n" + code +
                          "\nprint('torch' in sys.modules)"],
                         capture_output=True, text=True, check=True)
    return out.stdout.strip() == "True"


def test_solve_needs_no_torch_before_the_model():
    """`relpose solve` imports torch only where the geometry leaves photos to the model: nothing
    the command needs before the model is loaded may import torch."""
    assert not _imports_torch("from relpose_cli import api\n"
                              "from relpose_cli.cli import solve_cmd\n"
                              "from relpose_cli.data import autobox, folder\n"
                              "from relpose_cli.export import json_io\n"
                              "from relpose_cli.inference import colmap_engine, focal_calibration")


def test_help_needs_no_torch():
    """`relpose --help` lists every subcommand without importing torch (~2 s of start-up)."""
    assert not _imports_torch(
        "from typer.testing import CliRunner\n"
        "from relpose_cli.cli.app import SUBCOMMANDS, _register\n"
        "res = CliRunner().invoke(_register(SUBCOMMANDS), ['--help'])\n"
        "assert res.exit_code == 0 and 'train' in res.output, res.output")
