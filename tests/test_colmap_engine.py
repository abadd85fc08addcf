"""pycolmap as the geometric engine (`--geometry colmap`): reconstruction and hybrid v2."""

import builtins
import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from relpose_cli.geometry.rotations import random_rotations
from relpose_cli.inference.colmap_engine import Reconstruction, reconstruct
from relpose_cli.inference.pipeline import (
    MIN_REGISTERED,
    colmap_hybrid_rotations,
    estimate_rotations,
)
from relpose_cli.model.relpose import tiny_model

MESH = "gso/Perricone_MD_Chia_Serum"  # a held-out mesh with a print COLMAP can match


def _relative_errors(R: dict, truth: list[np.ndarray]) -> list[float]:
    keys = sorted(R)
    out = []
    for a in keys:
        for b in keys:
            if a < b:
                M = (R[b] @ R[a].T).T @ (truth[b] @ truth[a].T)
                out.append(math.degrees(math.acos(np.clip((np.trace(M) - 1) / 2, -1, 1))))
    return out


@pytest.fixture(scope="module")
def turntable(tmp_path_factory) -> tuple[list[Path], list[np.ndarray]]:
    """Eight 384-px views, 10° apart, of a shared mesh (skips without ../shared/meshes)."""
    from relpose_cli.synthetic.objects import list_objects, load_object
    from relpose_cli.synthetic.render import Camera, Lights, get_renderer
    from relpose_cli.synthetic.sequences import look_at_np

    specs = [o for v in list_objects().values() for o in v if o.name == MESH]
    if not specs:
        pytest.skip(f"{MESH} is not in ../shared/meshes")
    try:
        obj, renderer = load_object(specs[0]), get_renderer()
    except Exception as e:  # noqa: BLE001 - no mesh files or no headless GL here
        pytest.skip(f"cannot render {MESH}: {e}")
    folder = tmp_path_factory.mktemp("turntable")
    paths, Rs = [], []
    for k in range(8):
        az, el = math.radians(10 * k), math.radians(25)
        centre = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        R = look_at_np(centre, np.array([0.0, 0.0, 1.0]))
        cam = Camera(R, np.array([0.0, 0.0, 2.6]), 420, 420, 192, 192, 384, 384)
        rgb, alpha = renderer.render(obj, cam, Lights(np.array([[0.28, 0.19, 0.94]]),
                                                      np.ones((1, 3)), np.full(3, 0.5)))
        img = (rgb + np.full_like(rgb, 100) * (1 - alpha[..., None])).astype(np.uint8)
        paths.append(folder / f"{k}.png")
        Image.fromarray(img).save(paths[-1])
        Rs.append(R)
    return paths, Rs


def test_reconstruction_of_rendered_views_matches_the_truth(turntable):
    paths, truth = turntable
    rec = reconstruct(paths, [(384, 384)] * len(paths))
    assert len(rec.rotations) >= 5
    errors = _relative_errors(rec.rotations, truth)
    assert max(errors) < 2.0
    assert rec.focal == pytest.approx(420, rel=0.1)  # one shared camera, focal refined


def test_missing_pycolmap_is_one_warning_and_no_cameras(monkeypatch, caplog, tmp_path):
    real_import = builtins.__import__

    def no_pycolmap(name, *args, **kwargs):
        if name == "pycolmap":
            raise ImportError("no pycolmap")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_pycolmap)
    with caplog.at_level(logging.WARNING, logger="relpose"):
        rec = reconstruct([tmp_path / "a.png", tmp_path / "b.png"], [(8, 8)] * 2)
    assert rec.rotations == {} and rec.focal is None
    assert len([r for r in caplog.records if r.levelno >= logging.WARNING]) == 1


def test_failing_reconstruction_is_one_warning_and_no_cameras(monkeypatch, caplog, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")

    def broken(*args, **kwargs):
        raise RuntimeError("database is locked")

    monkeypatch.setattr(pycolmap, "extract_features", broken)
    paths = []
    for k in range(3):
        paths.append(tmp_path / f"{k}.png")
        Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(paths[-1])
    with caplog.at_level(logging.WARNING, logger="relpose"):
        rec = reconstruct(paths, [(16, 16)] * 3)
    assert rec.rotations == {}
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "database is locked" in warnings[0].getMessage()


@pytest.fixture(scope="module")
def model_and_images():
    g = torch.Generator().manual_seed(0)
    return tiny_model(), torch.randn(5, 3, 32, 32, generator=g)


def test_too_few_registered_is_learned_only_bit_for_bit(model_and_images):
    model, images = model_and_images
    R = random_rotations(MIN_REGISTERED - 1, torch.Generator().manual_seed(1),
                         torch.float64).numpy()
    recon = Reconstruction({k: R[k] for k in range(MIN_REGISTERED - 1)}, 500.0)
    with torch.no_grad():
        hybrid = colmap_hybrid_rotations(model, images, recon, seed=3)
        plain = estimate_rotations(model, images, seed=3)
    assert torch.equal(hybrid.rotations, plain.rotations)
    assert not hybrid.settings["colmap_used"]


@pytest.mark.parametrize("registered", [3, 5])
def test_registered_cameras_are_kept(model_and_images, registered):
    model, images = model_and_images
    R = random_rotations(5, torch.Generator().manual_seed(2), torch.float64).numpy()
    recon = Reconstruction({k: R[k] for k in range(5 - registered, 5)}, 500.0)
    with torch.no_grad():
        res = colmap_hybrid_rotations(model, images, recon, seed=0)
    out = {k: res.rotations[k].numpy() for k in range(5)}
    assert np.allclose(out[0], np.eye(3))  # the usual gauge
    kept = {k: out[k] for k in recon.rotations}
    assert max(_relative_errors(kept, list(R))) < 1e-3  # degrees
    assert res.settings["colmap_used"] and res.settings["colmap_registered"] == registered


def test_solve_cli_geometry_colmap(tmp_path):
    import json

    from typer.testing import CliRunner

    from relpose_cli.cli.app import app
    from relpose_cli.model.weights import save_checkpoint

    weights = save_checkpoint(tiny_model(), tmp_path / "tiny.pt")
    folder = Path(__file__).resolve().parent.parent / "sample_images" / "toy_car"
    out = tmp_path / "cams.json"
    runner = CliRunner()
    res = runner.invoke(app, ["solve", str(folder), "--out", str(out), "--weights", str(weights),
                              "--geometry", "colmap", "-q"])
    assert res.exit_code == 0, res.output
    solver = json.loads(out.read_text())["solver"]
    assert solver["geometry"] == "colmap" and solver["focal_source"] in ("colmap", "default")
    bad = runner.invoke(app, ["solve", str(folder), "--out", str(tmp_path / "x.json"),
                              "--weights", str(weights), "--geometry", "colmap",
                              "--register", str(out)])
    assert bad.exit_code == 2 and "cannot be combined" in bad.output
