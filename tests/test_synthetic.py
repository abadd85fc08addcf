"""Rendered training sequences: shapes, rotation validity, crops, splits, cache round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest

from relpose_cli.synthetic import procedural
from relpose_cli.synthetic.crops import crop_resize, jitter_box, mask_box
from relpose_cli.synthetic.objects import list_objects
from relpose_cli.synthetic.procedural import CATEGORIES, build, procedural_spec
from relpose_cli.synthetic.render import Lights
from relpose_cli.synthetic.sequences import build_cache, render_frame, render_views
from relpose_cli.synthetic.viewpoints import frame_camera, look_at_np, sample_rotations


def _check_rotations(R: np.ndarray) -> None:
    eye = np.eye(3)
    assert np.abs(R @ np.swapaxes(R, -1, -2) - eye).max() < 1e-5
    assert np.abs(np.linalg.det(R) - 1).max() < 1e-5


@pytest.mark.parametrize("mode", ["band", "sphere"])
def test_render_views_shapes(mode: str) -> None:
    rng = np.random.default_rng(0)
    images, R = render_views(procedural_spec("mug", 1), 3, rng, image_size=48, mode=mode)
    assert images.shape == (3, 48, 48, 3) and images.dtype == np.uint8
    assert R.shape == (3, 3, 3) and R.dtype == np.float64
    _check_rotations(R)
    assert images.std() > 5  # not blank


def test_look_at_np_matches_convention() -> None:
    centre = np.array([2.0, 1.0, 1.5])
    R = look_at_np(centre, np.array([0.0, 0.0, 1.0]))
    _check_rotations(R)
    # optical axis (camera +Z in world) points from the centre to the origin
    assert np.allclose(R[2], -centre / np.linalg.norm(centre))
    # world up appears up in the image: negative camera y
    assert (R @ np.array([0.0, 0.0, 1.0]))[1] < 0
    assert abs((R @ np.array([0.0, 0.0, 1.0]))[0]) < 1e-9  # no roll


def test_band_elevations() -> None:
    R = sample_rotations(np.random.default_rng(1), 400, "band")
    centres = -np.swapaxes(R, 1, 2)[:, :, 2]  # camera centre direction = -R^T e_z
    el = np.degrees(np.arcsin(centres[:, 2]))
    assert el.min() > -21 and el.max() < 61  # U(-10, 50) plus a ≤ 10° tilt of the up axis
    _check_rotations(R)


def test_crop_jitter_keeps_object_inside() -> None:
    rng = np.random.default_rng(2)
    for _ in range(500):
        x1, y1 = rng.uniform(0, 100, 2)
        box = np.array([x1, y1, x1 + rng.uniform(5, 80), y1 + rng.uniform(5, 80)])
        sq = jitter_box(box, rng)
        assert abs((sq[2] - sq[0]) - (sq[3] - sq[1])) < 1e-9
        eps = 1e-9
        assert (sq[:2] <= box[:2] + eps).all() and (sq[2:] >= box[2:] - eps).all()
    # on a real render: the whole mask survives the crop (its area is preserved)
    obj = build("toy_car", 0)
    cam = frame_camera(sample_rotations(rng, 1)[0], 3.0, 128, 0.7)
    img, alpha = render_frame(obj, cam, Lights.random(rng), np.zeros((128, 128, 3), np.float32))
    for _ in range(20):
        sq = jitter_box(mask_box(alpha), rng)
        crop = crop_resize(alpha, sq, 64)
        side = math.ceil(max(sq[2] - math.floor(sq[0]), sq[3] - math.floor(sq[1])))
        assert crop.sum() * (side / 64) ** 2 == pytest.approx(alpha.sum(), rel=0.02)


def test_render_views_deterministic() -> None:
    a = render_views(procedural_spec("bottle", 2), 2, np.random.default_rng(5), 32)
    b = render_views(procedural_spec("bottle", 2), 2, np.random.default_rng(5), 32)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_procedural_objects_normalised_and_deterministic() -> None:
    for cat in CATEGORIES:
        obj = procedural.build(cat, 0)
        v = obj.vertices()
        assert 0.99 < np.linalg.norm(v, axis=1).max() < 1.0 + 1e-4, cat
        assert np.abs((v.min(0) + v.max(0)) / 2).max() < 1e-4, cat
        spec = procedural_spec(cat, 0)
        assert spec.symmetry in {"none", "2", "4", "inf", "sphere"}
    procedural.build.cache_clear()
    again = procedural.build("mug", 0).vertices()
    assert np.array_equal(again, procedural._finish(
        CATEGORIES["mug"][1](np.random.default_rng(procedural._seed("build", "mug", 0)),
                             procedural.variant_symmetry("mug", 0)), "x").vertices())


def test_splits_disjoint_and_deterministic(tmp_path) -> None:
    kw = dict(n_train=5, n_val=2, n_test=2)
    a = list_objects(seed=0, **kw)
    b = list_objects(seed=0, **kw)
    assert {k: [o.name for o in v] for k, v in a.items()} == \
        {k: [o.name for o in v] for k, v in b.items()}
    names = {k: {o.name for o in v} for k, v in a.items()}
    keys = list(names)
    for i, k in enumerate(keys):
        for j in keys[i + 1:]:
            assert not names[k] & names[j], (k, j)
    train_cats = {o.category for o in a["train"]}
    assert not train_cats & {o.category for o in a["test_categories"]}
    assert {o.category for o in a["test"]} <= train_cats
    # symmetric cases are always in training
    assert {"ball", "can", "box", "mug"} <= train_cats
    # without a shared folder: procedural objects only
    c = list_objects(seed=0, shared=tmp_path / "missing", **kw)
    assert all(o.source == "procedural" for v in c.values() for o in v)
    assert len(list_objects(seed=1, shared=tmp_path / "missing", **kw)["test_categories"]) > 0


def test_build_cache_roundtrip_and_resume(tmp_path) -> None:
    objs = [procedural_spec("box", 0), procedural_spec("ball", 1)]
    kw = dict(split="train", n_sequences=3, views_per_seq=2, image_size=32, seed=0,
              shard_size=2, quiet=True, objects=objs)
    paths = build_cache(tmp_path / "c", **kw)
    assert [p.name for p in paths] == ["shard_00000.npz", "shard_00001.npz"]
    mtimes = [p.stat().st_mtime_ns for p in paths]
    build_cache(tmp_path / "c", **kw)  # resumable: finished shards are skipped
    assert [p.stat().st_mtime_ns for p in paths] == mtimes
    with np.load(paths[0]) as z:
        assert z["images"].shape == (2, 2, 32, 32, 3) and z["images"].dtype == np.uint8
        assert z["rotations"].shape == (2, 2, 3, 3) and z["rotations"].dtype == np.float32
        assert len(z["names"]) == len(z["categories"]) == len(z["symmetry"]) == 2
    with np.load(paths[1]) as z:
        assert z["images"].shape[0] == 1
        _check_rotations(z["rotations"].astype(np.float64))
    # reproducible from the seed
    build_cache(tmp_path / "d", **kw)
    with np.load(tmp_path / "d" / "shard_00001.npz") as z1, np.load(paths[1]) as z0:
        assert np.array_equal(z0["images"], z1["images"])


def test_frame_camera_fill() -> None:
    cam = frame_camera(np.eye(3), 3.0, 100, 0.5)
    # the unit sphere's silhouette radius is fill * frame / 2
    r = cam.fx * math.tan(math.asin(1 / 3.0))
    assert abs(r - 25.0) < 1e-9


def test_shared_mesh_loads_normalised(tmp_path, monkeypatch) -> None:
    from relpose_cli.synthetic import meshes

    specs = [s for s in meshes.list_mesh_specs() if s.source == "trimesh_samples"]
    if not specs:
        pytest.skip("shared meshes not available")
    monkeypatch.setenv("RELPOSE_CACHE", str(tmp_path))
    spec = min(specs, key=lambda s: s.name)  # CesiumMilkTruck (glb, textured)
    obj = meshes._load_mesh_file(spec)
    v = obj.vertices()
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(1.0, abs=1e-4)
    assert any(p.texture is not None for p in obj.parts)
    path = meshes._processed_path(spec)
    meshes._save_processed(path, obj)
    again = meshes._load_processed(path, spec.name)
    assert again is not None and np.array_equal(again.vertices(), v)
    images, R = render_views(again, 2, np.random.default_rng(0), 32)
    assert images.shape == (2, 32, 32, 3)
