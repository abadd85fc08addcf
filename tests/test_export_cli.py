"""`relpose export`: every format end to end, and the errors (exit code, one line, no partial
output, no traceback)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.export.colmap import read_colmap
from relpose_cli.export.json_io import read_cameras, write_cameras
from relpose_cli.geometry.cameras import Cameras

runner = CliRunner()


@pytest.fixture
def cams_json(tmp_path):
    R = Rotation.random(4, random_state=0).as_matrix()
    cams = Cameras.object_facing([f"p{k}.jpg" for k in range(4)], R, [640] * 4, [480] * 4,
                                 meta={"solver": {"method": "mst"}})
    return write_cameras(cams, tmp_path / "cams.json")


def run(*args: str):
    return runner.invoke(app, ["export", *map(str, args)])


def _assert_clean_error(res, text: str):
    assert res.exit_code == 2, res.output
    assert text in res.output
    assert "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    assert len(res.output.strip().splitlines()) == 1, res.output


@pytest.mark.parametrize("fmt, name", [("ply", "c.ply"), ("nerfstudio", "transforms.json"),
                                       ("plot", "c.png"), ("html", "c.html"),
                                       ("json", "copy.json")])
def test_export_file_formats(tmp_path, cams_json, fmt, name):
    out = tmp_path / name
    res = run(cams_json, "--to", fmt, "--out", out)
    assert res.exit_code == 0, res.output
    assert out.is_file() and out.stat().st_size > 0
    if fmt == "plot":
        assert Image.open(out).format == "PNG"
    # refused without --force, accepted with it
    res = run(cams_json, "--to", fmt, "--out", out)
    _assert_clean_error(res, "exists")
    assert run(cams_json, "--to", fmt, "--out", out, "--force").exit_code == 0


def test_export_colmap_and_back(tmp_path, cams_json):
    out = tmp_path / "sparse"
    res = run(cams_json, "--to", "colmap", "--out", out, "--shared-camera")
    assert res.exit_code == 0, res.output
    assert len(read_colmap(out)) == 4
    _assert_clean_error(run(cams_json, "--to", "colmap", "--out", out), "not empty")
    res = run(out, "--from", "colmap", "--out", tmp_path / "back.json")
    assert res.exit_code == 0, res.output
    a, b = read_cameras(cams_json), read_cameras(tmp_path / "back.json")
    assert a.names == b.names and np.allclose(a.R, b.R, atol=1e-12)
    assert np.allclose(a.t, b.t) and np.allclose(a.focal, b.focal)
    res = run(cams_json, "--to", "colmap", "--out", out, "--force", "--binary")
    assert res.exit_code == 0, res.output
    assert (out / "images.bin").exists()


def test_nerfstudio_images_root(tmp_path, cams_json):
    out = tmp_path / "transforms.json"
    res = run(cams_json, "--to", "nerfstudio", "--out", out, "--images-root", tmp_path / "photos")
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["frames"][0]["file_path"] == "photos/p0.jpg"


def test_plot_with_thumbnails(tmp_path, cams_json):
    photos = tmp_path / "photos"
    photos.mkdir()
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(photos / "p1.jpg")
    out = tmp_path / "c.png"
    res = run(cams_json, "--to", "plot", "--out", out, "--images-root", photos)
    assert res.exit_code == 0, res.output
    assert out.exists()


def test_cli_errors(tmp_path, cams_json):
    out = tmp_path / "o.ply"
    _assert_clean_error(run(cams_json, "--to", "obj", "--out", out), "unknown output format")
    _assert_clean_error(run(cams_json, "--out", out), "--to")
    _assert_clean_error(run(tmp_path / "missing.json", "--to", "ply", "--out", out), "not found")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    _assert_clean_error(run(bad, "--to", "ply", "--out", out), "not valid JSON")
    wrong = tmp_path / "wrong.json"
    doc = json.loads(cams_json.read_text())
    doc["images"][2]["t"] = [1, 2]
    wrong.write_text(json.dumps(doc))
    _assert_clean_error(run(wrong, "--to", "ply", "--out", out), "images[2]")
    _assert_clean_error(run(cams_json, "--to", "ply", "--out", out, "--binary"), "--binary")
    _assert_clean_error(run(cams_json, "--to", "ply", "--out", tmp_path / "no" / "o.ply"),
                        "does not exist")
    _assert_clean_error(run(tmp_path, "--from", "colmap", "--out", tmp_path / "x.json"),
                        "no COLMAP model")
    _assert_clean_error(run(cams_json, "--from", "bundler", "--out", out), "unknown input")
    # names with spaces: COLMAP refuses, and nothing is written
    doc = json.loads(cams_json.read_text())
    doc["images"][0]["name"] = "my photo.jpg"
    spaced = tmp_path / "spaced.json"
    spaced.write_text(json.dumps(doc))
    _assert_clean_error(run(spaced, "--to", "colmap", "--out", tmp_path / "m"), "spaces")
    _assert_clean_error(run(cams_json, "--to", "ply", "--out", out, "--scale", "-1"), "--scale")
    assert not out.exists() and not (tmp_path / "m").exists()
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]
    assert leftovers == []


def test_export_html_warns_and_goes_on_without_photos_or_a_model(tmp_path, cams_json, caplog):
    """A cams.json alone: the page with frusta only and one warning line; reconstructed cameras
    without their model, or a kept model that belongs to other photos: the page without points
    and one more warning line."""
    from relpose_cli.inference.sparse_model import SparseImage, SparseModel, write_sparse

    def warnings(*args) -> list[str]:
        caplog.clear()
        res = run(cams_json, "--to", "html", "--out", out, "--force", *args)
        assert res.exit_code == 0, res.output
        assert '"cloud": null' in out.read_text()
        return sorted(r.getMessage() for r in caplog.records if r.levelname == "WARNING")

    out = tmp_path / "v.html"
    no_photos = f"4 of 4 cameras have no photo in {tmp_path}: drawn without (see --images-root)"
    assert warnings() == [no_photos]
    cams = read_cameras(cams_json)
    write_cameras(cams, cams_json, fields=[{"source": "reconstruction",
                                            "translation": "reconstruction"}] * 4)
    assert warnings() == [no_photos, "the page has no points: the reconstruction's model "
                          f"{tmp_path / 'cams.sparse'} is missing"]
    stranger = SparseImage(name="other.jpg", camera=("PINHOLE", 640, 480, (500.0, 500.0, 320.0,
                                                                            240.0)),
                           R=np.eye(3), t=np.zeros(3), xy=np.zeros((0, 2)),
                           point3D=np.zeros(0, np.int64))
    write_sparse(SparseModel(images=[stranger]), tmp_path / "cams.sparse")
    got = warnings()
    assert got[0] == no_photos and got[1].startswith("the page has no points: the geometry's "
                                                     "model") and len(got) == 2
    assert warnings("--no-points") == [no_photos]


def test_export_html_options_are_checked(tmp_path, cams_json):
    _assert_clean_error(run(cams_json, "--to", "html", "--out", tmp_path / "v.html", "--gt",
                            tmp_path / "none.json"), "ground-truth file not found")
    _assert_clean_error(run(cams_json, "--to", "ply", "--out", tmp_path / "v.ply", "--thumb",
                            "64"), "only apply to --to html")
    _assert_clean_error(run(cams_json, "--to", "html", "--out", tmp_path / "v.html", "--thumb",
                            "4"), "at least 16 px")
    (tmp_path / "bad_gt.json").write_text("{}")
    _assert_clean_error(run(cams_json, "--to", "html", "--out", tmp_path / "v.html", "--gt",
                            tmp_path / "bad_gt.json"), "frames")
    assert not (tmp_path / "v.html").exists() and not (tmp_path / "v.ply").exists()
