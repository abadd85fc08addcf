"""pycolmap as the geometric engine (`--geometry auto|only`): reconstruction and hybrid v2."""

import logging
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scenes import hide_module  # tests/scenes.py

from relpose_cli.data.folder import displayed_mask, keypoint_region, load_photo_set
from relpose_cli.data.images import mask_box, orient_box
from relpose_cli.errors import RelposeError
from relpose_cli.geometry.rotations import random_rotations
from relpose_cli.inference.colmap_engine import (
    Reconstruction,
    _write_masks,
    reconstruct,
    supported,
)
from relpose_cli.inference.options import SolveOptions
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


def _mesh_and_renderer():
    """The test mesh and the GL renderer (skips without ../shared/meshes or headless GL)."""
    from relpose_cli.synthetic.objects import list_objects, load_object
    from relpose_cli.synthetic.render import get_renderer

    specs = [o for v in list_objects().values() for o in v if o.name == MESH]
    if not specs:
        pytest.skip(f"{MESH} is not in ../shared/meshes")
    try:
        return load_object(specs[0]), get_renderer()
    except Exception as e:  # noqa: BLE001 - no mesh files or no headless GL here
        pytest.skip(f"cannot render {MESH}: {e}")


def _orbit(k: int) -> np.ndarray:
    """R_cam_from_object of view k: azimuth 10° k, elevation 25°, looking at the centre."""
    from relpose_cli.synthetic.viewpoints import look_at_np

    az, el = math.radians(10 * k), math.radians(25)
    centre = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    return look_at_np(centre, np.array([0.0, 0.0, 1.0]))


@pytest.fixture(scope="module")
def turntable(tmp_path_factory) -> tuple[list[Path], list[np.ndarray]]:
    """Eight 384-px views, 10° apart, of a shared mesh (skips without ../shared/meshes)."""
    from relpose_cli.synthetic.render import Camera, Lights

    obj, renderer = _mesh_and_renderer()
    folder = tmp_path_factory.mktemp("turntable")
    paths, Rs = [], []
    for k in range(8):
        R = _orbit(k)
        cam = Camera(R, np.array([0.0, 0.0, 2.6]), 420, 420, 192, 192, 384, 384)
        rgb, alpha = renderer.render(obj, cam, Lights(np.array([[0.28, 0.19, 0.94]]),
                                                      np.ones((1, 3)), np.full(3, 0.5)))
        img = (rgb + np.full_like(rgb, 100) * (1 - alpha[..., None])).astype(np.uint8)
        paths.append(folder / f"{k}.png")
        Image.fromarray(img).save(paths[-1])
        Rs.append(R)
    return paths, Rs


@pytest.fixture(scope="module")
def still_turntable(tmp_path_factory) -> tuple[list[Path], list[np.ndarray], list[np.ndarray]]:
    """The mesh turning on a turntable: eight 384-px views, 10° apart, in front of one still
    textured wall (the project's procedural labels), lit from the still camera -> paths,
    alpha masks, truth R (camera in the object frame)."""
    from relpose_cli.synthetic.render import Camera, Lights
    from relpose_cli.synthetic.textures import tex_label

    obj, renderer = _mesh_and_renderer()
    rng = np.random.default_rng(0)
    wall = np.concatenate([np.concatenate([tex_label(rng, 96) for _ in range(4)], 1)
                           for _ in range(4)], 0).astype(np.float32)
    folder = tmp_path_factory.mktemp("still_turntable")
    paths, masks, Rs = [], [], []
    for k in range(8):
        R = _orbit(k)
        cam = Camera(R, np.array([0.0, 0.0, 2.6]), 420, 420, 192, 192, 384, 384)
        lights = Lights(np.array([[0.3, -0.6, -0.74]]) @ R, np.ones((1, 3)), np.full(3, 0.4))
        rgb, alpha = renderer.render(obj, cam, lights)
        img = rgb + wall * (1 - alpha[..., None])
        paths.append(folder / f"{k}.png")
        Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(paths[-1])
        masks.append(alpha)
        Rs.append(R)
    return paths, masks, Rs


def test_reconstruction_of_rendered_views_matches_the_truth(turntable):
    paths, truth = turntable
    rec = reconstruct(paths, [(384, 384)] * len(paths))
    assert len(rec.rotations) >= 5
    errors = _relative_errors(rec.rotations, truth)
    assert max(errors) < 2.0
    assert rec.verified_edges >= 1
    assert rec.focal == pytest.approx(420, rel=0.1)  # one shared camera, focal refined


def test_database_ids_follow_the_photo_order(turntable, monkeypatch):
    """The mappers' results depend on image ids; pycolmap's extractor threads would hand them
    out as images finish, so runs on the same photos differed. Ids are fixed before extraction."""
    import pycolmap

    paths, _ = turntable
    seen = []
    real = pycolmap.match_exhaustive

    def spy(database, **kwargs):
        db = pycolmap.Database.open(database)
        seen.extend((im.image_id, im.name) for im in db.read_all_images())
        db.close()
        return real(database, **kwargs)

    monkeypatch.setattr(pycolmap, "match_exhaustive", spy)
    reconstruct(paths, [(384, 384)] * len(paths))
    names = [name for _, name in sorted(seen)]
    assert len(names) == len(paths) and names == sorted(names)


def _angle(M: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(M) - 1) / 2, -1, 1)))


def test_masks_follow_the_turning_object_not_the_still_background(still_turntable):
    paths, masks, truth = still_turntable
    sizes = [(384, 384)] * len(paths)
    rec = reconstruct(paths, sizes, masks=masks)
    assert len(rec.rotations) >= 5  # 5 of 8 with COLMAP's matching defaults, 6 before
    # 2.3–2.6° in most runs, 4.0° once in a full CI run (COLMAP's threaded matching and RANSAC
    # are not repeatable); the room's answer would be off by up to 70°
    assert max(_relative_errors(rec.rotations, truth)) < 6.0
    # without masks the still wall outvotes the object: what registers turns < 15° where the
    # object turned up to 70° (14° with the global mapper's 8 cameras; or nothing registers)
    room = reconstruct(paths, sizes)
    keys = sorted(room.rotations)
    turned = [_angle(room.rotations[b] @ room.rotations[a].T) for a in keys for b in keys
              if a < b]
    assert max(turned, default=0.0) < 20.0


def test_missing_pycolmap_is_one_warning_and_no_cameras(monkeypatch, caplog, tmp_path):
    hide_module(monkeypatch, "pycolmap")
    ran = []
    with caplog.at_level(logging.WARNING, logger="relpose"):
        rec = reconstruct([tmp_path / "a.png", tmp_path / "b.png"], [(8, 8)] * 2,
                          beside=lambda: ran.append(1))
    assert rec.rotations == {} and rec.focal is None
    assert len([r for r in caplog.records if r.levelno >= logging.WARNING]) == 1
    assert ran == [1]  # the work beside it runs all the same


def _blank_photos(folder: Path, n: int, side: int) -> list[Path]:
    """n black side x side PNGs in folder."""
    paths = [folder / f"{k}.png" for k in range(n)]
    for p in paths:
        Image.fromarray(np.zeros((side, side, 3), np.uint8)).save(p)
    return paths


def test_failing_reconstruction_is_one_warning_and_no_cameras(monkeypatch, caplog, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")

    def broken(*args, **kwargs):
        raise RuntimeError("database is locked")

    monkeypatch.setattr(pycolmap, "extract_features", broken)
    paths = _blank_photos(tmp_path, 3, 16)
    with caplog.at_level(logging.WARNING, logger="relpose"):
        rec = reconstruct(paths, [(16, 16)] * 3)
    assert rec.rotations == {}
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "database is locked" in warnings[0].getMessage()


def test_work_beside_starts_once_matches_are_verified_and_its_error_is_raised(monkeypatch,
                                                                           tmp_path):
    """The automatic boxes run beside the mappers, not beside SIFT (whose threads they slowed),
    exactly once; an error of theirs reaches the caller."""
    pycolmap = pytest.importorskip("pycolmap")
    order = []
    real = pycolmap.match_exhaustive

    def matching(*args, **kwargs):
        order.append("matching")
        return real(*args, **kwargs)

    monkeypatch.setattr(pycolmap, "match_exhaustive", matching)
    paths = _blank_photos(tmp_path, 3, 16)
    reconstruct(paths, [(16, 16)] * 3, beside=lambda: order.append("beside"))
    assert order == ["matching", "beside"]

    def fails():
        raise RelposeError("unreadable photo")

    with pytest.raises(RelposeError, match="unreadable photo"):
        reconstruct(paths, [(16, 16)] * 3, beside=fails)


def test_sift_threads_fill_every_core_in_the_last_round():
    from relpose_cli.inference.colmap_engine import extraction_threads

    assert {n: extraction_threads(n, 2) for n in (2, 3, 4, 5, 7, 20, 21)} == {
        2: 2, 3: 3, 4: 2, 5: 3, 7: 4, 20: 2, 21: 3}
    assert extraction_threads(5, 1) == 1 and extraction_threads(3, 8) == 8
    assert all(extraction_threads(n, 4) <= 9 for n in range(1, 60))


def test_sift_features_do_not_depend_on_the_thread_count(tmp_path):
    """What lets `extraction_threads` choose freely: each photo's keypoints and descriptors
    are the same with 2 SIFT threads as with 3 (read back by name: the ids follow the
    threads, which `import_in_order` fixes in the engine)."""
    pycolmap = pytest.importorskip("pycolmap")
    from relpose_cli.synthetic.textures import tex_label

    rng = np.random.default_rng(1)
    names = []
    for k in range(5):
        names.append(f"{k}.png")
        Image.fromarray(tex_label(rng, 160).astype(np.uint8)).save(tmp_path / names[-1])
    features = []
    for threads in (2, 3):
        db = tmp_path / f"{threads}.db"
        options = pycolmap.FeatureExtractionOptions()
        options.num_threads = threads
        pycolmap.extract_features(db, tmp_path, image_names=names, extraction_options=options,
                                  device=pycolmap.Device.cpu)
        database = pycolmap.Database.open(db)
        ids = {im.name: im.image_id for im in database.read_all_images()}
        features.append([(np.asarray(database.read_keypoints(ids[n])),
                          np.asarray(database.read_descriptors(ids[n]).data)) for n in names])
        database.close()
    assert sum(len(k) for k, _ in features[0]) > 50
    for (k2, d2), (k3, d3) in zip(*features, strict=True):
        assert np.array_equal(k2, k3) and np.array_equal(d2, d3)


def test_support_keeps_cameras_the_geometry_pins_down():
    from relpose_cli.inference import colmap_engine as ce

    low, few, many = ce.MIN_POINTS - 1, ce.MIN_POINTS, ce.WELL_SEEN
    strong, weak = ce.MIN_EDGE_INLIERS, ce.MIN_EDGE_INLIERS - 1
    points = {0: few, 1: few, 2: few, 3: many, 4: low, 5: few}
    edges = [(0, 1, strong),  # a general edge pins both ends
             (2, 5, weak),  # too few inliers: neither end is pinned by it
             (4, 0, 500),  # 4 sees too few points, whatever its edges
             (5, 9, 500)]  # 9 is not registered: no support for 5
    assert supported(points, edges) == [0, 1, 3]  # 3: seen by many points, no edge needed
    assert supported({}, edges) == []


@pytest.mark.parametrize("orientation", range(1, 9))
def test_displayed_mask_turns_with_the_photo(orientation):
    stored = np.zeros((40, 60), np.float32)  # drawn on the stored pixels (60 x 40)
    stored[5:15, 10:30] = 1.0
    size = (40, 60) if orientation in (5, 6, 7, 8) else (60, 40)
    shown = displayed_mask(stored, size, orientation)
    assert shown.shape == (size[1], size[0])
    if orientation in (5, 6, 7, 8):  # a stored-size mask turns with the photo, as its box does
        assert mask_box(shown) == orient_box(mask_box(stored), orientation, 60, 40)
    else:  # stored and displayed sizes agree: taken as drawn on the displayed photo, as boxes
        assert np.array_equal(shown, stored)
    scaled = displayed_mask(np.kron(shown, np.ones((2, 2), np.float32)), size, orientation)
    assert np.abs(scaled - shown).max() < 0.51  # a 2x mask, resized back


def test_given_masks_become_the_colmap_mask_files(tmp_path):
    masks = tmp_path / "masks"
    masks.mkdir()
    obj = np.zeros((40, 60), np.uint8)
    obj[10:20, 30:40] = 255
    stored = tmp_path / "stored.png"  # photo 2 is EXIF-rotated; its mask is in stored pixels
    Image.fromarray(obj).save(stored)
    names, sizes = ["0.png", "1.png", "2.png", "3.png"], [(60, 40)] * 3 + [(40, 60)]
    boxes = [(0, 0, 30, 20), (5, 6, 25, 30), None, None]
    given = [obj, None, None, stored]
    assert _write_masks(masks, names, sizes, boxes, given, [1, 1, 1, 6])

    def written(k: int) -> np.ndarray:
        return np.asarray(Image.open(masks / f"{names[k]}.png")) > 0

    assert np.array_equal(written(0), obj > 0)  # the mask as given
    box = np.zeros((40, 60), bool)
    box[6:30, 5:25] = True
    assert np.array_equal(written(1), box)  # no mask: its box
    assert written(2).all()  # neither: the whole image
    turned = displayed_mask(stored, (40, 60), 6) > 0.5
    assert np.array_equal(written(3), turned)
    assert not _write_masks(masks, names, sizes, None, [None] * 4)
    # a soft mask (CO3D's) keeps features where it is above half scale, as the reference
    # pipeline binarizes it (v > 127), not from the boxes' 0.4
    soft = np.tile(np.linspace(0, 255, 60).round().astype(np.uint8), (40, 1))
    assert _write_masks(masks, names[:1], sizes[:1], None, [soft])
    assert np.array_equal(written(0), soft > 127) and not np.array_equal(soft > 127, soft > 102)


def test_reconstruct_hands_the_extractor_the_masks(monkeypatch, tmp_path):
    pycolmap = pytest.importorskip("pycolmap")

    seen = {}

    def capture(db, images, image_names, reader_options, **kwargs):
        folder = Path(reader_options.mask_path)
        seen.update({n: np.asarray(Image.open(folder / f"{n}.png")) > 0 for n in image_names})
        raise RuntimeError("stop here")

    monkeypatch.setattr(pycolmap, "extract_features", capture)
    paths = _blank_photos(tmp_path, 2, 50)
    obj = np.zeros((50, 50), bool)
    obj[20:30, 20:30] = True
    rec = reconstruct(paths, [(50, 50)] * 2, [None, (0, 0, 10, 10)], masks=[obj, None])
    assert rec.rotations == {}
    assert np.array_equal(seen["000.png"], obj)
    assert seen["001.png"].sum() == 100  # the box


def test_photo_set_keeps_its_mask_files(tmp_path):
    d = tmp_path / "set"
    (d / "images").mkdir(parents=True)
    (d / "masks").mkdir()
    for k in range(2):
        Image.fromarray(np.full((40, 60, 3), 40 * k, np.uint8)).save(d / "images" / f"{k}.png")
        m = np.zeros((40, 60), np.uint8)
        m[10:20, 5:30] = 255
        Image.fromarray(m).save(d / "masks" / f"{k}.png")
    ps = load_photo_set(d)
    assert ps.mask_paths == [d / "masks" / "0.png", d / "masks" / "1.png"]
    assert keypoint_region(ps)[1] == ps.mask_paths  # flat: a still background
    (d / "bboxes.json").write_text("[[0, 0, 10, 10], [0, 0, 10, 10]]")  # boxes win over masks
    ps = load_photo_set(d)
    assert ps.mask_paths == [] and keypoint_region(ps)[1] is None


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
        hybrid = colmap_hybrid_rotations(model, images, recon, SolveOptions(seed=3))
        plain = estimate_rotations(model, images, SolveOptions(seed=3))
    assert torch.equal(hybrid.rotations, plain.rotations)
    assert not hybrid.settings["colmap_used"]


@pytest.mark.parametrize("registered", [3, 5])
def test_registered_cameras_are_kept(model_and_images, registered):
    model, images = model_and_images
    R = random_rotations(5, torch.Generator().manual_seed(2), torch.float64).numpy()
    recon = Reconstruction({k: R[k] for k in range(5 - registered, 5)}, 500.0)
    with torch.no_grad():
        res = colmap_hybrid_rotations(model, images, recon)
    out = {k: res.rotations[k].numpy() for k in range(5)}
    assert np.allclose(out[0], np.eye(3))  # the usual gauge
    kept = {k: out[k] for k in recon.rotations}
    assert max(_relative_errors(kept, list(R))) < 1e-3  # degrees
    assert res.settings["colmap_used"] and res.settings["colmap_registered"] == registered


def test_solve_cli_default_geometry_runs_pycolmap(tmp_path):
    import json

    from typer.testing import CliRunner

    from relpose_cli.cli.app import app
    from relpose_cli.model.weights import save_checkpoint

    weights = save_checkpoint(tiny_model(), tmp_path / "tiny.pt")
    folder = Path(__file__).resolve().parent.parent / "sample_images" / "toy_car"
    out = tmp_path / "cams.json"
    runner = CliRunner()
    res = runner.invoke(app, ["solve", str(folder), "--out", str(out), "--weights", str(weights),
                              "-q"])
    assert res.exit_code == 0, res.output
    solver = json.loads(out.read_text())["solver"]
    assert solver["geometry"] == "auto" and solver["focal_source"] in ("colmap", "default")
    assert "colmap_registered" in solver
    bad = runner.invoke(app, ["solve", str(folder), "--out", str(tmp_path / "x.json"),
                              "--weights", str(weights), "--geometry", "only",
                              "--register", str(out)])
    assert bad.exit_code == 2 and "cannot be combined" in bad.output


def _exif_model(model: str) -> bytes:
    ex = Image.Exif()
    ex[0x010F], ex[0x0110] = model.split()
    return ex.tobytes()


def test_heic_photos_from_two_phones_get_a_camera_each(turntable, tmp_path, monkeypatch):
    """HEIC, which COLMAP cannot read, reaches it as copies; photos of two phones (EXIF model)
    get two cameras, and the views still register as accurately."""

    from relpose_cli.data.images import camera_model, heif_available

    paths, truth = turntable
    photos = []
    for k, p in enumerate(paths):
        suffix = ".heic" if k % 2 and heif_available() else ".jpg"
        photos.append(tmp_path / f"{k}{suffix}")
        Image.open(p).save(photos[-1], quality=95,
                           exif=_exif_model("Apple iPhone" if k < 4 else "Google Pixel"))
    models = [camera_model(p) for p in photos]
    assert models == ["Apple iPhone"] * 4 + ["Google Pixel"] * 4
    from relpose_cli.inference import colmap_engine

    seen = {}
    real = colmap_engine.run_mapper

    def spy(pycolmap, database, *args):  # the first mapping runs on the shared cameras
        db = pycolmap.Database.open(database)
        seen.setdefault("cameras", {im.name: im.camera_id for im in db.read_all_images()})
        db.close()
        return real(pycolmap, database, *args)

    monkeypatch.setattr(colmap_engine, "run_mapper", spy)
    rec = reconstruct(photos, [(384, 384)] * 8, models=models)
    cams = seen["cameras"]
    assert len(set(cams.values())) == 2
    assert len({cams[n] for n in cams if n.startswith("cam00/")}) == 1
    # all eight registered (both mappers, the incremental one kept), the worst pair 3.3°
    assert len(rec.rotations) >= 5 and max(_relative_errors(rec.rotations, truth)) < 4.0
    assert rec.focal is None  # two cameras: no shared focal
    assert all(f == pytest.approx(420, rel=0.15) for f in rec.focals.values())


def test_large_photos_reach_colmap_as_smaller_copies_in_photo_pixels(turntable, monkeypatch):
    """Photos above LARGE_SIDE are handed over at the SIFT size: the cameras, the focal and the
    kept model's 2D points come back in the photos' own pixels."""
    from relpose_cli.data import images
    from relpose_cli.inference import colmap_engine

    monkeypatch.setattr(images, "LARGE_SIDE", 300)
    monkeypatch.setattr(colmap_engine, "MAX_IMAGE_SIZE", 320)
    paths, truth = turntable
    rec = reconstruct(paths, [(384, 384)] * len(paths))
    assert len(rec.rotations) >= 5 and max(_relative_errors(rec.rotations, truth)) < 3.0
    # the small views pin the focal less well than the full ones (510 px back in photo
    # pixels here, the incremental mapper's; 429 px on the full views): x 1.2 of the copies
    assert rec.focal == pytest.approx(420, rel=0.25)
    sparse = rec.sparse
    assert sparse.images[0].camera[3][0] == pytest.approx(rec.focal)
    assert all(im.camera[1:3] == (384, 384) for im in sparse.images)
    assert sparse.images[0].camera[3][1] == pytest.approx(192)  # principal point, photo pixels
    xy = np.concatenate([im.xy for im in sparse.images])
    assert xy.max() > 320 and xy.min() >= 0 and xy.max() <= 384
