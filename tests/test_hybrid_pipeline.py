"""Two-view geometry wired into the pipeline, `relpose solve --geometry` and the eval methods."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image
from test_geometry import _scene
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.eval import evaluate as ev
from relpose_cli.eval.metrics import relative_rotation_errors
from relpose_cli.inference import geometry as geo
from relpose_cli.inference import pipeline as pl
from relpose_cli.inference.solvers import coordinate_ascent, mst

runner = CliRunner()
TABLE = {"level": 2, "coarse_level": 1, "top_cells": 8}  # small tables keep the tests fast
GT_CONVENTION = "opencv world-to-camera: x_cam = R @ X_world + t"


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


@pytest.fixture(scope="module")
def cube():
    """Three views 20° apart of a textured cube: full images, boxes, Ks (focal 420), R."""
    return _scene([0, 20, 40])


@pytest.fixture(scope="module")
def cube_factors(cube):
    images, boxes, Ks, _ = cube
    return pl.estimate_geometry_factors(images, boxes, Ks)


def _images(n: int = 4, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, 3, 32, 32, generator=gen)


# ------------------------------------------------------------------------------ pipeline


def test_without_factors_hybrid_is_learned_only_bit_for_bit(model):
    images = _images()
    with torch.no_grad():
        off = pl.estimate_rotations(model, images, seed=3, iterations=2, geometry="off", **TABLE)
        auto = pl.estimate_rotations(model, images, seed=3, iterations=2, geometry="auto",
                                     factors={}, **TABLE)
    assert torch.equal(off.rotations, auto.rotations)
    assert torch.equal(off.confidence, auto.confidence)
    assert off.history == auto.history
    assert auto.settings["geometry"] == "auto" and auto.settings["geometry_factors"] == 0
    assert not auto.settings["geometry_refined"]
    assert auto.settings["evaluations"] == off.settings["evaluations"]


def test_hybrid_scorer_with_no_factors_leaves_the_solvers_unchanged(model):
    # the wrapper itself (not only the pipeline's shortcut) must be transparent
    images = _images(5, seed=1)
    with torch.no_grad():
        base = pl.build_scorer(model, images, **TABLE)
        wrapped = geo.HybridScorer(base, {})
        results = []
        for scorer in (base, wrapped):
            init = mst(scorer).rotations
            gen = torch.Generator().manual_seed(0)
            results.append(coordinate_ascent(scorer, init, gen, iterations=2))
    assert torch.equal(results[0].rotations, results[1].rotations)
    assert results[0].history == results[1].history


def test_geometry_only_recovers_the_cube_without_a_model(cube, cube_factors):
    _, _, _, R_gt = cube
    assert len(cube_factors) >= 2
    res = pl.estimate_rotations(None, torch.zeros(3, 3, 8, 8), geometry="only",
                                factors=cube_factors, level=2)
    assert torch.allclose(res.rotations[0], torch.eye(3, dtype=res.rotations.dtype))
    errors = relative_rotation_errors(res.rotations, R_gt)
    assert errors.max() < 3.0, errors
    s = res.settings
    assert s["geometry"] == "only" and s["geometry_factors"] == len(cube_factors)
    assert s["evaluations"] == 0 and s["grid_level"] == 2 and s["geometry_refined"]
    assert res.table.energies.shape == (3, 3, 72 * 8**2)


def test_hybrid_with_factors_follows_the_geometry(model, cube, cube_factors):
    _, _, _, R_gt = cube
    images = _images(3, seed=2)  # the learned energies know nothing of the cube
    with torch.no_grad():
        off = pl.estimate_rotations(model, images, iterations=2, geometry="off", **TABLE)
        auto = pl.estimate_rotations(model, images, iterations=2, geometry="auto",
                                     factors=cube_factors, geometry_weight=50.0, **TABLE)
    assert auto.settings["geometry_refined"] and auto.settings["geometry_weight"] == 50.0
    assert relative_rotation_errors(auto.rotations, R_gt).max() < 3.0
    assert relative_rotation_errors(off.rotations, R_gt).max() > 3.0
    assert auto.settings["evaluations"] >= off.settings["evaluations"]  # the model table is read


def test_bad_geometry_mode_is_a_clear_error(model):
    from relpose_cli.errors import RelposeError

    with pytest.raises(RelposeError, match="--geometry must be one of"):
        pl.estimate_rotations(model, _images(2), geometry="sometimes", **TABLE)


def test_geometry_only_warns_about_unconnected_images(caplog):
    f = geo.Factor(np.eye(3), 100, 0.5, 1.0, 100.0)
    assert pl._unreached(4, {(0, 1): f, (2, 3): f}) == [2, 3]
    assert pl._unreached(3, {(1, 0): f, (2, 1): f}) == []
    with caplog.at_level("WARNING", logger="relpose"):
        pl.estimate_rotations(None, torch.zeros(3, 3, 8, 8), method="mst", geometry="only",
                              factors={(0, 1): f}, level=1)
    assert "1 of 3 images share no two-view factor" in caplog.text


# --------------------------------------------------------------------------- relpose solve


def _cube_folder(root, cube, gt: bool = True):
    images, boxes, Ks, R = cube
    (root / "images").mkdir(parents=True)
    frames = []
    for k, im in enumerate(images):
        Image.fromarray(im).save(root / "images" / f"v{k}.png")
        frames.append({"file": f"images/v{k}.png", "width": im.shape[1], "height": im.shape[0],
                       "K": Ks[k].tolist(), "R": R[k].tolist(), "t": [0, 0, 3]})
    (root / "bboxes.json").write_text(json.dumps({f"v{k}.png": list(map(float, b))
                                                  for k, b in enumerate(boxes)}))
    if gt:
        doc = {"convention": GT_CONVENTION, "frames": frames}
        (root / "cameras_gt.json").write_text(json.dumps(doc))
    return root


@pytest.mark.parametrize("mode", ["off", "auto", "only"])
def test_solve_geometry_modes_write_their_settings(tmp_path, weights, cube, mode):
    root = _cube_folder(tmp_path / "cube", cube)
    out = tmp_path / "cams.json"
    res = runner.invoke(app, [
        "solve", str(root), "--out", str(out), "--weights", str(weights), "--iterations", "2",
        "--grid-level", "2", "--focal", "420", "--geometry", mode, "--geometry-weight", "20",
    ])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    solver = doc["solver"]
    assert solver["geometry"] == mode and solver["method"] == "coordinate-ascent"
    assert [im["name"] for im in doc["images"]] == ["v0.png", "v1.png", "v2.png"]
    if mode == "off":
        assert solver["geometry_factors"] == 0 and "geometry_focal" not in solver
        assert "two-view geometry" not in res.output
    else:
        assert solver["geometry_factors"] >= 2 and solver["geometry_refined"]
        assert solver["geometry_focal"] == {"option": 3} and solver["geometry_weight"] == 20.0
        assert "two-view geometry" in res.output  # the Rich progress task
        assert "Acc@15 100.0%" in res.output  # the cube's geometry decides
    if mode == "only":
        assert doc["model"] is None and solver["evaluations"] == 0
    else:
        assert doc["model"]["name"] == "tiny.pt"


def test_solve_defaults_match_the_geometry_module():
    import inspect

    from relpose_cli.cli.solve_cmd import command

    params = inspect.signature(command).parameters
    assert params["geometry"].default == "auto"
    assert params["geometry_weight"].default == geo.DEFAULT_WEIGHT


def test_solve_geometry_bad_options(tmp_path, weights, cube):
    root = _cube_folder(tmp_path / "cube", cube, gt=False)
    out = tmp_path / "cams.json"
    base = ["solve", str(root), "--out", str(out), "--weights", str(weights)]
    res = runner.invoke(app, [*base, "--geometry", "maybe"])
    assert res.exit_code == 2 and "--geometry must be one of" in res.output
    res = runner.invoke(app, [*base, "--geometry-weight", "-1"])
    assert res.exit_code == 2 and "--geometry-weight" in res.output
    res = runner.invoke(app, [*base, "--geometry", "only", "--register", str(out)])
    assert res.exit_code == 2 and "--register" in res.output
    assert "Traceback" not in res.output and not out.exists()


def test_intrinsics_from_option_exif_or_default(tmp_path):
    from relpose_cli.cli.solve_cmd import _exif_focal, _intrinsics
    from relpose_cli.data.folder import load_crops, load_photo_set

    folder = tmp_path / "set"
    folder.mkdir()
    rng = np.random.default_rng(0)
    exif = Image.Exif()
    exif.get_ifd(0x8769)[41989] = 28  # FocalLengthIn35mmFilm
    Image.fromarray(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)).save(
        folder / "a.jpg", exif=exif)
    Image.fromarray(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8)).save(folder / "b.png")
    assert _exif_focal(folder / "a.jpg", 40, 30) == pytest.approx(28 * 50 / math.hypot(36, 24))
    assert _exif_focal(folder / "b.png", 40, 30) is None
    ps = load_photo_set(folder)
    crops = load_crops(ps, 16)
    Ks, sources = _intrinsics(ps, crops, None)
    assert sources == ["exif", "default"]
    assert Ks[0][0, 0] == pytest.approx(28 * 50 / math.hypot(36, 24))
    assert np.allclose(Ks[1], geo.default_intrinsics(40, 30))
    Ks, sources = _intrinsics(ps, crops, 77.0)
    assert sources == ["option", "option"] and all(K[0, 0] == 77.0 for K in Ks)


# ------------------------------------------------------------------------------ relpose eval


def test_eval_hybrid_and_geometry_only_on_a_folder(tmp_path, weights, cube):
    _cube_folder(tmp_path / "photos" / "cube", cube)
    out = tmp_path / "res.json"
    res = runner.invoke(app, [
        "eval", "--dataset", "folder", "--root", str(tmp_path / "photos"), "--n", "3",
        "--method", "mst,hybrid,geometry-only", "--weights", str(weights), "--image-size", "32",
        "--iterations", "1", "--samples", "0", "-q", "--out", str(out),
    ])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    rows = {r["method"]: r for r in doc["rows"]}
    assert set(rows) == {"mst", "hybrid", "geometry-only"}
    assert all("acc15" in r and "acc30" in r for r in doc["rows"] + doc["summary"])
    assert rows["geometry-only"]["acc15"] == 1.0  # the folder's own K (focal 420) is used
    summ = {s["method"] for s in doc["summary"]}
    assert {"hybrid", "geometry-only"} <= summ


def test_eval_geometry_only_needs_no_model_on_synthetic(tmp_path, monkeypatch):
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


def test_synthetic_views_carry_their_crop_intrinsics():
    from relpose_cli.synthetic.objects import list_objects
    from relpose_cli.synthetic.sequences import crop_intrinsics, crop_resize, render_views

    spec = list_objects()["test"][0]
    rng = np.random.default_rng(0)
    _, _, boxes, cams = render_views(spec, 2, rng, image_size=64, return_boxes=True)
    for cam, box in zip(cams, boxes, strict=True):
        K = crop_intrinsics(cam.K, box, 64)
        assert ev.plausible_K(K, 64, 64)
        # K projects like the full camera shifted to the crop origin and scaled to the crop
        X = np.array([0.05, -0.03, 0.02])
        u, v = cam.project(X[None])[0]
        x1, y1 = np.floor(box[:2])
        s = K[0, 0] / cam.fx
        xc = cam.R @ X + cam.t
        assert np.allclose((K @ (xc / xc[2]))[:2], [(u - x1) * s, (v - y1) * s])
        # ... which is where crop_resize puts a marker pixel (centre at index + 0.5)
        frame = np.zeros((cam.height, cam.width, 3), np.uint8)
        frame[int(v), int(u)] = 255
        crop = crop_resize(frame, box, 64).astype(float).sum(-1)
        ys, xs = np.nonzero(crop)
        w = crop[ys, xs]
        centre = np.array([(xs * w).sum(), (ys * w).sum()]) / w.sum() + 0.5
        want = (np.array([int(u), int(v)]) + 0.5 - [x1, y1]) * s
        assert np.abs(centre - want).max() < 0.75, (centre, want)
    assert not ev.plausible_K(np.eye(3), 64, 64)
