"""Automatic object boxes (relpose_cli.data.autobox) and their wiring into solve / pairwise /
export: procedural scenes made here with numpy + OpenCV, a tiny random model for the CLI."""

from __future__ import annotations

import json
import logging

import cv2
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.data import autobox
from relpose_cli.data.folder import load_photo_set

runner = CliRunner()
H, W = 240, 320


def scene(rng: np.random.Generator) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """A striped red/yellow mug near the centre of a cluttered background -> (image, true box).

    The clutter (40 random rectangles and discs in colours other than the mug's, on a random
    gradient with noise) moves from view to view; the mug stays near the centre.
    """
    g = np.linspace(0, 1, H)[:, None, None]
    c0, c1 = rng.integers(60, 140, 3), rng.integers(60, 140, 3)
    img = (c0 * (1 - g) + c1 * g + np.zeros((H, W, 3))).astype(np.uint8)
    cx, cy = W / 2 + rng.uniform(-0.06, 0.06) * W, H / 2 + rng.uniform(-0.06, 0.06) * H
    ax, ay = rng.uniform(0.14, 0.2) * W, rng.uniform(0.22, 0.3) * H
    for _ in range(40):
        col = (int(rng.integers(0, 140)), int(rng.integers(0, 256)), int(rng.integers(0, 256)))
        x, y = int(rng.integers(0, W)), int(rng.integers(0, H))
        if ((x - cx) / (1.4 * ax + 30)) ** 2 + ((y - cy) / (1.2 * ay + 30)) ** 2 < 1:
            continue  # clutter around the object, not on it
        if rng.random() < 0.5:
            size = (x + int(rng.integers(10, 50)), y + int(rng.integers(10, 50)))
            cv2.rectangle(img, (x, y), size, col, -1)
        else:
            cv2.circle(img, (x, y), int(rng.integers(5, 25)), col, -1)
    img = np.clip(img + rng.normal(0, 6, img.shape), 0, 255).astype(np.uint8)
    mask = np.zeros((H, W), np.uint8)
    cv2.ellipse(mask, (int(cx), int(cy)), (int(ax), int(ay)), float(rng.uniform(-20, 20)), 0,
                360, 255, -1)
    cv2.circle(mask, (int(cx + ax), int(cy)), int(ay * 0.45), 255, 9)  # the handle
    mug = np.zeros_like(img)
    mug[:] = (200, 30, 40)
    mug[(np.arange(H) // 8) % 2 == 0] = (240, 220, 60)
    mug = np.clip(mug * np.linspace(0.7, 1.1, W)[None, :, None], 0, 255).astype(np.uint8)
    m = mask > 0
    img[m] = mug[m]
    ys, xs = np.nonzero(m)
    return img, (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))


def make_set(folder, n: int = 4, seed: int = 0, blank: int | None = None):
    """folder/images/v<k>.png: n views of the scene (view `blank`: plain grey, no object)."""
    (folder / "images").mkdir(parents=True)
    rng = np.random.default_rng(seed)
    truth = []
    for k in range(n):
        img, box = scene(rng)
        if k == blank:
            img = np.full_like(img, 128)
        Image.fromarray(img).save(folder / "images" / f"v{k}.png")
        truth.append(box)
    return folder, truth


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    from relpose_cli.model.relpose import tiny_model
    from relpose_cli.model.weights import save_checkpoint

    path = tmp_path_factory.mktemp("w") / "tiny.pt"
    save_checkpoint(tiny_model(), path)
    return path


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    return make_set(tmp_path_factory.mktemp("set") / "mugs")


def _solve(folder, out, weights, *args):
    return runner.invoke(app, ["solve", str(folder), "--out", str(out), "--weights",
                               str(weights), "--geometry", "off", "--method", "mst", "-q", *args])


# ---------------------------------------------------------------------------------------------
# The estimator


def test_object_on_clutter_gets_its_box(photos):
    folder, truth = photos
    paths = sorted((folder / "images").iterdir())
    boxes, sources = autobox.auto_boxes(paths)
    assert sources == ["auto"] * 4
    for box, true in zip(boxes, truth, strict=True):
        assert autobox.iou(box, true) >= 0.8


def test_guard_falls_back_with_one_warning(tmp_path, caplog):
    folder, _ = make_set(tmp_path / "s", n=4, seed=1, blank=2)
    with caplog.at_level(logging.WARNING, logger="relpose"):
        boxes, sources = autobox.auto_boxes(sorted((folder / "images").iterdir()))
    assert sources == ["auto", "auto", "whole", "auto"] and boxes[2] is None
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "v2.png" in warnings[0].getMessage()
    assert "\n" not in warnings[0].getMessage()


def test_implausible_reasons():
    sizes = [(100, 100)] * 4
    boxes = [(1.0, 1.0, 3.0, 3.0), (0.0, 0.0, 100.0, 100.0), (20.0, 20.0, 80.0, 80.0),
             (25.0, 25.0, 75.0, 75.0)]
    assert autobox.implausible(boxes, sizes) == ["tiny", "touches all four borders", None, None]
    boxes = [(20.0, 20.0, 80.0, 80.0), (25.0, 25.0, 75.0, 75.0), (22.0, 22.0, 78.0, 78.0),
             (45.0, 45.0, 55.0, 57.0), None]
    reasons = autobox.implausible(boxes, sizes + [(100, 100)])
    assert reasons[:3] == [None, None, None]
    assert reasons[3] == "far from the other photos' size" and reasons[4] == "no object found"


def test_load_photo_set_modes_and_explicit_boxes_win(photos, tmp_path):
    folder, _ = photos
    assert load_photo_set(folder).boxes is None  # library default: the old whole image
    whole = load_photo_set(folder, box="whole")
    assert whole.boxes is None and whole.box_sources == ["whole"] * 4
    auto = load_photo_set(folder, box="auto")
    assert auto.box_sources == ["auto"] * 4 and all(b is not None for b in auto.boxes)
    given = tmp_path / "bboxes.json"
    given.write_text(json.dumps({f"v{k}.png": [10, 10, 50, 60] for k in range(4)}))
    ps = load_photo_set(folder, bboxes=given, box="auto")
    assert ps.box_sources == ["bboxes"] * 4 and ps.boxes[0] == (10.0, 10.0, 50.0, 60.0)
    masks = tmp_path / "masks"
    masks.mkdir()
    for k in range(4):
        m = np.zeros((H, W), np.uint8)
        m[20:40, 30:90] = 255
        Image.fromarray(m).save(masks / f"v{k}.png")
    ps = load_photo_set(folder, masks=masks, box="auto")
    assert ps.box_sources == ["masks"] * 4 and ps.boxes[1] == (30.0, 20.0, 90.0, 40.0)


def test_missing_box_rows_mean_whole_image(photos):
    from relpose_cli.data.co3d import Sequence, frame_image_and_box

    folder, _ = photos
    paths = sorted((folder / "images").iterdir())[:2]
    seq = Sequence("s", "mug", paths, np.stack([np.eye(3)] * 2), np.zeros((2, 3)),
                   np.stack([np.eye(3)] * 2), np.array([[W, H]] * 2),
                   boxes=np.array([[1.0, 2.0, 30.0, 40.0], [np.nan] * 4]))
    assert frame_image_and_box(seq, 0)[1] == (1.0, 2.0, 30.0, 40.0)
    assert frame_image_and_box(seq, 1)[1] is None


# ---------------------------------------------------------------------------------------------
# The CLI


def test_solve_writes_boxes_and_save_boxes_reads_back(photos, weights, tmp_path):
    folder, truth = photos
    out, saved = tmp_path / "cams.json", tmp_path / "boxes.json"
    res = _solve(folder, out, weights, "--save-boxes", str(saved))
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    for im, true in zip(doc["images"], truth, strict=True):
        assert {"name", "width", "height", "R_cam_from_world", "t", "focal",
                "confidence"} <= set(im)
        assert im["box_source"] == "auto" and autobox.iou(im["box"], true) >= 0.8
    mapping = json.loads(saved.read_text())
    assert sorted(mapping) == [f"v{k}.png" for k in range(4)]
    back = load_photo_set(folder, bboxes=saved)
    for box, im in zip(back.boxes, doc["images"], strict=True):
        assert np.allclose(box, im["box"], atol=0.01)


def test_box_whole_is_the_old_behaviour(photos, weights, tmp_path):
    folder, _ = photos
    res = _solve(folder, tmp_path / "c.json", weights, "--box", "whole")
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "c.json").read_text())
    assert [im["box_source"] for im in doc["images"]] == ["whole"] * 4
    assert doc["images"][0]["box"] == [0.0, 0.0, float(W), float(H)]


def test_save_boxes_roundtrip_with_exif_rotation(tmp_path):
    from relpose_cli.data.folder import write_bboxes

    folder, _ = make_set(tmp_path / "s", n=3, seed=2)
    p = folder / "images" / "v0.png"
    exif = Image.Exif()
    exif[0x0112] = 6  # displayed rotated 90° clockwise
    Image.open(p).save(folder / "images" / "v0.jpg", exif=exif, quality=95)
    p.unlink()
    ps = load_photo_set(folder, box="auto")
    assert ps.sizes[0] == (H, W) and ps.box_sources[0] == "auto"
    write_bboxes(ps, tmp_path / "b.json")
    back = load_photo_set(folder, bboxes=tmp_path / "b.json")
    assert np.allclose(back.boxes, ps.boxes, atol=0.01)


def test_bad_inputs_one_line_exit_2(photos, weights, tmp_path):
    folder, _ = photos
    out = tmp_path / "c.json"
    for args in (["--box", "magic"], ["--save-boxes", str(tmp_path / "no" / "b.json")]):
        res = _solve(folder, out, weights, *args)
        assert res.exit_code == 2 and "Traceback" not in res.output
        assert "error:" in res.output and len(res.output.strip().splitlines()) == 1
        assert not out.exists()
    img = sorted((folder / "images").iterdir())
    res = runner.invoke(app, ["pairwise", str(img[0]), str(img[1]), "--box", "nope",
                              "--weights", str(weights)])
    assert res.exit_code == 2 and "Traceback" not in res.output and "--box" in res.output
    res = runner.invoke(app, ["eval", "--dataset", "folder", "--root", str(folder),
                              "--box", "nope"])
    assert res.exit_code == 2 and "Traceback" not in res.output


def test_pairwise_auto_box_runs(photos, weights):
    folder, _ = photos
    img = sorted((folder / "images").iterdir())
    res = runner.invoke(app, ["pairwise", str(img[0]), str(img[1]), "--weights", str(weights),
                              "--samples", "500", "--top", "2"])
    assert res.exit_code == 0, res.output


def test_html_shows_photos_with_boxes(photos, weights, tmp_path):
    folder, _ = photos
    cams = tmp_path / "cams.json"
    assert _solve(folder, cams, weights).exit_code == 0
    page = tmp_path / "view.html"
    res = runner.invoke(app, ["export", str(cams), "--to", "html", "--out", str(page),
                              "--images-root", str(folder)])
    assert res.exit_code == 0, res.output
    text = page.read_text()
    data = json.loads(text.split('type="application/json">')[1].split("</script>")[0])
    for cam in data["cams"]:
        assert cam["thumb"].startswith("data:image/jpeg;base64,") and cam["box_source"] == "auto"
        assert 0 <= cam["box"][0] < cam["box"][2] <= 1 and 0 <= cam["box"][1] < cam["box"][3] <= 1
    res = runner.invoke(app, ["export", str(cams), "--to", "html", "--out",
                              str(tmp_path / "v2.html"), "--images-root", str(tmp_path / "no")])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert not (tmp_path / "v2.html").exists()


@pytest.mark.parametrize("category", ["toy_car", "chair"])
def test_rendered_object_on_a_cluttered_backdrop_gets_its_box(tmp_path, category):
    """The project's renderer: a procedural object in front of a moving noise backdrop."""
    from relpose_cli.synthetic.backgrounds import Backdrop
    from relpose_cli.synthetic.crops import mask_box
    from relpose_cli.synthetic.objects import load_object
    from relpose_cli.synthetic.procedural import procedural_spec
    from relpose_cli.synthetic.render import Lights
    from relpose_cli.synthetic.sequences import render_frame
    from relpose_cli.synthetic.viewpoints import frame_camera, sample_rotations

    rng = np.random.default_rng(1)
    try:
        obj = load_object(procedural_spec(category, 3))
        rotations = sample_rotations(rng, 5, "band")
        lights = Lights.random(rng)
        backdrop = Backdrop(rng, 320, "noise")
        paths, truth = [], []
        for k, R in enumerate(rotations):
            img, alpha = render_frame(obj, frame_camera(R, 3.0, 320, 0.6), lights,
                                      backdrop.view(R))
            truth.append(mask_box(alpha))
            paths.append(tmp_path / f"{k}.png")
            Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(paths[-1])
    except Exception as e:  # noqa: BLE001 - no headless GL on this machine
        pytest.skip(f"no renderer: {e}")
    boxes, sources = autobox.auto_boxes(paths)
    assert sources == ["auto"] * 5
    assert min(autobox.iou(b, t) for b, t in zip(boxes, truth, strict=True)) >= 0.8


def test_object_cut_by_the_frame_reaches_the_border():
    """A striped column running off the top and bottom of the photo: GrabCut's starting
    rectangle stops 5 % short of those borders, the box must not."""
    rng = np.random.default_rng(3)
    img = np.clip(rng.normal(90, 8, (120, 160, 3)), 0, 255).astype(np.uint8)
    img[:, 55:105] = (200, 30, 40)
    img[(np.arange(120) // 6) % 2 == 0, 55:105] = (240, 220, 60)
    box = autobox.grabcut_centre_box(img)
    assert box is not None
    assert box[1] == 0.0 and box[3] == 120.0
    assert abs(box[0] - 55) <= 2 and abs(box[2] - 105) <= 2
