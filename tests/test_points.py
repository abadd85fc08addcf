"""Points and translations from the geometry: a rendered walk-around (a textured object in a
textured room), reconstructed by pycolmap, exported with its points and read back."""

import base64
import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scenes import look_at, render_walk  # tests/scenes.py
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.export.json_io import (
    read_cameras,
    read_image_fields,
    write_cameras,
)
from relpose_cli.export.points import (
    geometry_cameras,
    object_frame,
    reconstructed_indices,
    triangulate,
    undistorted,
)
from relpose_cli.geometry.cameras import Cameras
from relpose_cli.inference.sparse_model import (
    SparseImage,
    SparseModel,
    keep_sparse,
    read_sparse,
    sparse_path,
)

SIZE, FOCAL, DIST = 384, 400.0, 2.6


@pytest.fixture(scope="module")
def walk_around(tmp_path_factory):
    """Eight 384-px views walking around the box, 12° apart -> (folder, names, truth R, t)."""
    folder = tmp_path_factory.mktemp("walk")
    names, Rs, ts = render_walk(folder, 8, SIZE, SIZE, FOCAL, DIST, 12, lambda k: 20)
    return folder, names, Rs, ts


@pytest.fixture(scope="module")
def reconstruction(walk_around):
    from relpose_cli.inference.colmap_engine import reconstruct

    folder, names, _, _ = walk_around
    rec = reconstruct([folder / n for n in names], [(SIZE, SIZE)] * len(names))
    if len(rec.rotations) < 6:
        pytest.fail(f"the walk-around registered only {len(rec.rotations)} views")
    return rec


def _final_cameras(rec, names, drop: int) -> tuple[Cameras, list[int]]:
    """The cameras solve writes: the reconstruction's rotations (gauged on the first), except
    image `drop`, given a rotation 20° off as if the learned model had placed it."""
    keys = sorted(rec.rotations)
    anchor = rec.rotations[keys[0]].T
    R = np.stack([rec.rotations.get(k, np.eye(3)) @ anchor for k in range(len(names))])
    a = math.radians(20)
    R[drop] = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0],
                        [0, 0, 1]]) @ R[drop]
    cams = Cameras.object_facing(names, R, [SIZE] * len(names), [SIZE] * len(names),
                                 distance=1.0, focal=rec.focal)
    return cams, [k for k in keys if k != drop]


def test_exported_points_reproject_with_the_final_cameras(walk_around, reconstruction,
                                                          tmp_path):
    import pycolmap
    from typer.testing import CliRunner

    from relpose_cli.cli.app import app

    folder, names, R_true, t_true = walk_around
    cams, kept = _final_cameras(reconstruction, names, drop=3)
    final, fields = geometry_cameras(cams, reconstruction.sparse, kept, 1.0, groups=[0] * 8)
    assert [f["translation"] for f in fields] == [
        "reconstruction" if k in kept else "object-facing" for k in range(8)]
    assert [f["source"] for f in fields] == [
        "reconstruction" if k in kept else "learned" for k in range(8)]
    out = tmp_path / "cams.json"
    write_cameras(final, out, fields=fields)
    assert keep_sparse(reconstruction.sparse, out) == tmp_path / "cams.sparse"
    doc = json.loads(out.read_text())
    assert doc["format"] == "relpose.cameras/2"
    assert read_image_fields(out)["view_3.png"] == {"source": "learned",
                                                     "translation": "object-facing",
                                                     "camera": 0}
    # the object's centre is the origin, the reconstructed cameras at mean distance 1, placed
    # as the truth has them (all 2.6 from the centre); the learned one object-facing
    C = final.centres()
    assert np.linalg.norm(C[kept], axis=1) == pytest.approx(np.ones(len(kept)), abs=0.02)
    assert np.allclose(final.t[3], [0, 0, 1])
    C_true = -np.einsum("kji,kj->ki", R_true, t_true) / DIST
    gaps = [np.linalg.norm(C[a] - C[b]) for a in kept for b in kept if a < b]
    gaps_true = [np.linalg.norm(C_true[a] - C_true[b]) for a in kept for b in kept if a < b]
    assert np.allclose(gaps, gaps_true, rtol=0.03, atol=0.005)

    model = tmp_path / "model"
    result = CliRunner().invoke(app, ["export", str(out), "--to", "colmap", "--out", str(model)])
    assert result.exit_code == 0, result.output
    rec = pycolmap.Reconstruction(str(model))
    assert rec.num_points3D() > 200
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 2.0
    assert len(rec.cameras) == 1  # one camera group: one PINHOLE camera
    back = read_cameras(out)
    by_name = {im.name: im for im in rec.images.values()}
    for k, name in enumerate(back.names):
        im = by_name[name]
        pose = im.cam_from_world()
        assert np.allclose(pose.rotation.matrix(), back.R[k], atol=1e-9)
        assert np.allclose(pose.translation, back.t[k], atol=1e-9)
        assert im.camera.model.name == "PINHOLE"
        assert np.allclose(im.camera.params, [back.focal[k], back.focal[k], SIZE / 2, SIZE / 2])
        if k in kept:  # every registered image has its 2D points, the kept ones observe points
            assert im.num_points3D > 20
    assert by_name["view_3.png"].num_points3D == 0  # its camera is not the reconstruction's
    assert by_name["view_3.png"].num_points2D() > 0
    # --no-points: the cameras alone, as before
    bare = tmp_path / "bare"
    result = CliRunner().invoke(app, ["export", str(out), "--to", "colmap", "--out", str(bare),
                                      "--no-points"])
    assert result.exit_code == 0 and pycolmap.Reconstruction(str(bare)).num_points3D() == 0


def test_the_kept_model_reads_back_as_it_was_written(reconstruction, tmp_path):
    folder = keep_sparse(reconstruction.sparse, tmp_path / "cams.json")
    back = read_sparse(folder)
    a, b = reconstruction.sparse, back
    assert a.names() == b.names() and len(a.points) == len(b.points) > 100
    for x, y in zip(a.images, b.images, strict=True):
        assert x.camera[0] == y.camera[0] == "SIMPLE_RADIAL" and x.camera[1:3] == y.camera[1:3]
        assert np.allclose(x.camera[3], y.camera[3]) and np.allclose(x.xy, y.xy)
        assert np.allclose(x.R, y.R, atol=1e-9) and np.array_equal(x.point3D, y.point3D)
    pid = next(iter(a.points))
    assert np.allclose(a.points[pid][0], b.points[pid][0])
    assert a.points[pid][3] == b.points[pid][3]
    assert keep_sparse(None, tmp_path / "cams.json") is None and not folder.exists()


def test_object_frame_recovers_a_known_similarity():
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation

    R_f = Rotation.random(5, random_state=rng).as_matrix()
    t_f = np.tile([0.0, 0.0, 2.0], (5, 1))  # all looking at the origin from distance 2
    t_f += rng.normal(scale=0.0, size=t_f.shape)
    A = Rotation.random(random_state=rng).as_matrix()
    c, s = np.array([0.3, -1.0, 2.0]), 0.25
    # the model's frame: X_model = c + A X_f / s; its cameras R_m = R_f A^T, t_m = t_f/s - R_m c
    R_m = R_f @ A.T
    t_m = t_f / s - np.einsum("kij,j->ki", R_m, c)
    A2, c2, s2 = object_frame(R_m, t_m, R_f, 2.0)
    assert np.allclose(A2, A) and np.allclose(c2, c) and s2 == pytest.approx(s)
    assert object_frame(R_m[:1], t_m[:1], R_f[:1], 1.0) is None


def test_triangulation_of_a_synthetic_track_is_exact_and_drops_outliers():
    """Three cameras on a known scene, one radial term: the undistorted observations give the
    points back; an observation off by 30 px is dropped from its track."""
    from relpose_cli.geometry.cameras import Cameras as C

    rng = np.random.default_rng(2)
    X = rng.uniform(-0.5, 0.5, size=(40, 3))
    names = ["a.png", "b.png", "c.png"]
    R = np.stack([look_at(np.array([2.0 * math.cos(a), 2.0 * math.sin(a), 0.5]))
                  for a in (0.0, 0.3, 0.6)])
    centres = np.stack([[2.0 * math.cos(a), 2.0 * math.sin(a), 0.5] for a in (0.0, 0.3, 0.6)])
    t = -np.einsum("kij,kj->ki", R, centres)
    cams = C(names, R, t, [300.0] * 3, [320] * 3, [240] * 3, [1.0] * 3)
    k1 = 0.05
    images, points = [], {}
    for i in range(3):
        xc = X @ R[i].T + t[i]
        u = xc[:, :2] / xc[:, 2:]
        d = u * (1 + k1 * (u**2).sum(1, keepdims=True))
        xy = d * 300.0 + [160, 120]
        if i == 2:
            xy[0] += 30.0
        images.append(SparseImage(names[i], ("SIMPLE_RADIAL", 320, 240, (300.0, 160, 120, k1)),
                                  R[i], t[i], xy, np.arange(40)))
    for j in range(40):
        points[j] = (X[j], np.array([1, 2, 3], np.uint8), 0.0, [(0, j), (1, j), (2, j)])
    sparse = SparseModel(images, points)
    assert np.allclose(undistorted(images[0]), (X @ R[0].T + t[0])[:, :2]
                       / (X @ R[0].T + t[0])[:, 2:] * 300 + [160, 120], atol=1e-6)
    pts = triangulate(cams, sparse, [0, 1, 2])
    assert len(pts.points) == 40
    for j, (xyz, _rgb, err, track) in pts.points.items():
        assert np.allclose(xyz, X[j], atol=1e-5)
        assert len(track) == (2 if j == 0 else 3) and err < 1e-3
    assert pts.ids[2][0] == -1 and pts.ids[2][1] == 1
    assert len(triangulate(cams, sparse, [0]).points) == 0  # one posed camera: no points


def test_cams_json_version_1_still_reads(tmp_path):
    doc = {"format": "relpose.cameras/1", "convention": "opencv world-to-camera",
           "images": [{"name": "a.jpg", "width": 4, "height": 3, "R_cam_from_world": np.eye(3)
                       .tolist(), "t": [0, 0, 1], "focal": 3.0}]}
    path = tmp_path / "old.json"
    path.write_text(json.dumps(doc))
    assert read_cameras(path).names == ["a.jpg"]
    assert read_image_fields(path) == {"a.jpg": {}}
    assert sparse_path(Path("x/cams.json")) == Path("x/cams.sparse")
    assert sparse_path(Path("x/cams")) == Path("x/cams.sparse")


def test_points_are_coloured_from_the_photos(walk_around, reconstruction):
    folder, _, _, _ = walk_around
    sparse = reconstruction.sparse
    diffs = []
    for _, rgb, _, track in list(sparse.points.values())[:200]:
        a, b = track[0]
        im = sparse.images[a]
        photo = np.asarray(Image.open(folder / im.name).convert("RGB"))
        x, y = im.xy[b]
        diffs.append(np.abs(photo[int(y), int(x)].astype(int) - rgb).mean())
    assert np.median(diffs) < 15  # the mean over the track's views, near each one's pixel
    assert len({tuple(p[1]) for p in sparse.points.values()}) > 20  # not one colour for all


def test_reconstructed_indices_follow_the_solve_settings():
    from relpose_cli.inference.colmap_engine import Reconstruction

    recon = Reconstruction({k: np.eye(3) for k in (0, 2, 3, 5)})
    assert reconstructed_indices({"geometry": "only"}, recon, 5) == [0, 2, 3]
    auto = {"geometry": "auto", "colmap_used": True, "colmap_contradicted": [2]}
    assert reconstructed_indices(auto, recon, 6) == [0, 3, 5]
    assert reconstructed_indices({**auto, "colmap_used": False}, recon, 6) == []
    assert reconstructed_indices({"geometry": "off"}, recon, 6) == []
    assert reconstructed_indices({"geometry": "only"}, None, 6) == []


def test_solve_keeps_points_for_colmap(walk_around, tmp_path):
    import pycolmap

    folder, names, _, _ = walk_around
    out = tmp_path / "cams.json"
    res = CliRunner().invoke(app, ["solve", str(folder), "--out", str(out), "-q", "--colmap",
                              str(tmp_path / "sparse"), "--html", str(tmp_path / "view.html")])
    assert res.exit_code == 0, res.output
    doc = json.loads(out.read_text())
    kinds = [im["translation"] for im in doc["images"]]
    assert kinds.count("reconstruction") >= 6, kinds
    assert (tmp_path / "cams.sparse" / "points3D.txt").is_file()
    rec = pycolmap.Reconstruction(str(tmp_path / "sparse"))
    rec.update_point_3d_errors()
    assert rec.num_points3D() > 100 and rec.compute_mean_reprojection_error() < 2.0
    C = np.array([-np.array(im["R_cam_from_world"]).T @ im["t"] for im in doc["images"]])
    assert np.allclose(np.linalg.norm(C, axis=1).mean(), 1.0, atol=1e-6)  # mean distance d
    # the viewer has the same points, in cams.json's frame: about the object, inside the cameras
    page = (tmp_path / "view.html").read_text()
    cloud = json.loads(page.split('type="application/json">')[1].split("</script>")[0])["cloud"]
    xyz = np.frombuffer(base64.b64decode(cloud["xyz"]), "<f4").reshape(-1, 3)
    assert len(xyz) == rec.num_points3D() and np.median(np.linalg.norm(xyz, axis=1)) < 0.9
    # geometry off afterwards: the stale model goes
    res = CliRunner().invoke(app, ["solve", str(folder), "--out", str(out), "-q",
                                   "--geometry", "off"])
    assert res.exit_code == 0 and not (tmp_path / "cams.sparse").exists()
