"""Exporters, each read back with an independent reader (pycolmap, trimesh, json, Pillow).

The known-camera scene: four cameras on a circle of radius 2 in the world XY plane, looking at the
origin, world +Z up (so image up, -Y_cam, is world +Z). Rotations are built here from first
principles, not with the package's look_at.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from relpose_cli.errors import RelposeError
from relpose_cli.export.colmap import colmap_text, read_colmap, write_colmap
from relpose_cli.export.html import PageInputs, viewer_data, write_html
from relpose_cli.export.json_io import FORMAT, read_cameras, write_cameras
from relpose_cli.export.nerfstudio import write_transforms
from relpose_cli.export.plots import write_plot
from relpose_cli.export.ply import FACES_PER_CAMERA, VERTS_PER_CAMERA, camera_colours, write_ply
from relpose_cli.geometry.cameras import Cameras

RADIUS = 2.0


def circle_cameras(n: int = 4) -> Cameras:
    R, t = [], []
    for k in range(n):
        th = 2 * np.pi * k / n
        C = RADIUS * np.array([np.cos(th), np.sin(th), 0.0])
        z = -C / np.linalg.norm(C)
        y = np.array([0.0, 0.0, -1.0])
        x = np.cross(y, z)
        Rk = np.stack([x, y, z])
        R.append(Rk)
        t.append(-Rk @ C)
    return Cameras([f"view_{k}.jpg" for k in range(n)], np.stack(R), np.stack(t),
                   np.full(n, 500.0), np.full(n, 640), np.full(n, 480),
                   np.linspace(0.4, 1.0, n),
                   {"model": {"name": "tiny", "sha256": "ab" * 32},
                    "solver": {"method": "coordinate-ascent", "iterations": 5, "seed": 0}})


def random_cameras(n: int = 6) -> Cameras:
    rng = np.random.default_rng(0)
    R = Rotation.random(n, random_state=1).as_matrix()
    return Cameras([f"img{k:02d}.png" for k in range(n)], R, rng.normal(size=(n, 3)),
                   rng.uniform(300, 900, n), rng.integers(100, 1000, n), rng.integers(100, 1000, n),
                   rng.uniform(0, 1, n))


def expected_centres(n: int = 4) -> np.ndarray:
    th = 2 * np.pi * np.arange(n) / n
    return RADIUS * np.stack([np.cos(th), np.sin(th), np.zeros(n)], 1)


def test_circle_fixture_is_consistent():
    cams = circle_cameras()
    assert np.allclose(cams.centres(), expected_centres())
    assert np.allclose(np.linalg.det(cams.R), 1.0)


# -- cams.json ---------------------------------------------------------------------------------


def test_json_roundtrip_and_schema(tmp_path):
    cams = random_cameras()
    cams.meta = {"model": {"name": "m", "sha256": "0" * 64}, "solver": {"method": "mst"},
                 "distance": 1.0}
    p = write_cameras(cams, tmp_path / "cams.json")
    doc = json.loads(p.read_text())
    assert doc["format"] == FORMAT and "opencv" in doc["convention"]
    assert doc["model"]["name"] == "m" and doc["solver"]["method"] == "mst"
    assert set(doc["images"][0]) == {"name", "width", "height", "R_cam_from_world", "t", "focal",
                                     "confidence"}
    back = read_cameras(p)
    assert back.names == cams.names
    for a in ("R", "t", "focal", "width", "height", "confidence"):
        assert np.array_equal(getattr(back, a), getattr(cams, a)), a
    assert back.meta["solver"] == {"method": "mst"} and back.meta["distance"] == 1.0


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d.update(format="other/2"), "format"),
        (lambda d: d.pop("convention"), "convention"),
        (lambda d: d.update(images=[]), "images"),
        (lambda d: d["images"][1].pop("focal"), "focal"),
        (lambda d: d["images"][1].update(focal=-3), "focal"),
        (lambda d: d["images"][0].update(R_cam_from_world=[[1, 0], [0, 1]]), "R_cam_from_world"),
        (lambda d: d["images"][0].update(R_cam_from_world=[[2, 0, 0], [0, 1, 0], [0, 0, 1]]),
         "R_cam_from_world"),
        (lambda d: d["images"][2].update(t=[0, 0]), ".t"),
        (lambda d: d["images"][2].update(width=10.5), "width"),
        (lambda d: d["images"][2].update(confidence=1.5), "confidence"),
        (lambda d: d["images"][3].update(name=d["images"][0]["name"]), "twice"),
    ],
)
def test_json_schema_errors_name_the_field(tmp_path, mutate, field):
    p = write_cameras(random_cameras(), tmp_path / "cams.json")
    doc = json.loads(p.read_text())
    mutate(doc)
    p.write_text(json.dumps(doc))
    with pytest.raises(RelposeError, match=field):
        read_cameras(p)


def test_json_not_json(tmp_path):
    p = tmp_path / "cams.json"
    p.write_text("{nope")
    with pytest.raises(RelposeError, match="not valid JSON"):
        read_cameras(p)
    with pytest.raises(RelposeError, match="not found"):
        read_cameras(tmp_path / "missing.json")


# -- COLMAP ------------------------------------------------------------------------------------


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_read_back_with_pycolmap(tmp_path, binary):
    pycolmap = pytest.importorskip("pycolmap")
    cams = random_cameras()
    out = write_colmap(cams, tmp_path / "sparse", binary=binary)
    rec = pycolmap.Reconstruction(str(out))
    assert rec.num_images() == len(cams) and rec.num_cameras() == len(cams)
    by_name = {im.name: im for im in rec.images.values()}
    for i, name in enumerate(cams.names):
        im = by_name[name]
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        M = np.asarray(pose.matrix())
        assert np.allclose(M[:, :3], cams.R[i], atol=1e-6)
        assert np.allclose(M[:, 3], cams.t[i], atol=1e-6)
        assert np.allclose(np.asarray(im.projection_center()), cams.centres()[i], atol=1e-6)
        cam = rec.cameras[im.camera_id]
        assert cam.width == cams.width[i] and cam.height == cams.height[i]
        assert np.allclose(cam.params, [cams.focal[i], cams.focal[i], cams.width[i] / 2,
                                        cams.height[i] / 2])
    if binary:
        assert (out / "images.bin").exists() and not (out / "images.txt").exists()


def test_colmap_text_layout_and_own_reader(tmp_path):
    cams = circle_cameras()
    out = write_colmap(cams, tmp_path / "m", shared_camera=True)
    lines = (out / "images.txt").read_text().split("\n")
    data = [ln for ln in lines if not ln.startswith("#")]
    # image line, empty POINTS2D line, ... ; trailing newline
    assert all(data[2 * k + 1] == "" for k in range(4))
    first = data[0].split()
    assert first[0] == "1" and first[8] == "1" and first[9] == "view_0.jpg"
    q = np.array([float(v) for v in first[1:5]])
    assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
    cam_lines = [ln for ln in (out / "cameras.txt").read_text().splitlines()
                 if not ln.startswith("#")]
    assert cam_lines == ["1 PINHOLE 640 480 500.0 500.0 320.0 240.0"]
    assert (out / "points3D.txt").exists()
    back = read_colmap(out)
    assert back.names == cams.names
    assert np.allclose(back.R, cams.R, atol=1e-12) and np.allclose(back.t, cams.t, atol=1e-12)
    assert np.allclose(back.centres(), expected_centres(), atol=1e-12)
    assert np.allclose(back.focal, 500.0)


def test_colmap_errors_and_overwrite(tmp_path):
    cams = random_cameras(3)
    with pytest.raises(RelposeError, match="same size"):
        colmap_text(cams, shared_camera=True)
    cams.names[1] = "a b.png"
    with pytest.raises(RelposeError, match="spaces"):
        write_colmap(cams, tmp_path / "m")
    assert not (tmp_path / "m").exists()
    assert [p.name for p in tmp_path.iterdir()] == []  # no temp folder left behind
    # rewriting text over a binary model removes the stale .bin files
    good = random_cameras(3)
    write_colmap(good, tmp_path / "m2", binary=True)
    (tmp_path / "m2" / "keep.txt").write_text("user file")
    write_colmap(good, tmp_path / "m2")
    names = sorted(p.name for p in (tmp_path / "m2").iterdir())
    assert "images.bin" not in names and "images.txt" in names and "keep.txt" in names
    assert np.allclose(read_colmap(tmp_path / "m2").R, good.R)
    with pytest.raises(RelposeError, match="no COLMAP model"):
        read_colmap(tmp_path)


# -- PLY ---------------------------------------------------------------------------------------


def test_ply_loads_in_trimesh_with_geometry_and_colours(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    cams = circle_cameras()
    p = write_ply(cams, tmp_path / "cams.ply", scale=0.5)
    assert p.read_text().startswith("ply\nformat ascii 1.0\n")
    mesh = trimesh.load(p, process=False)
    n = len(cams)
    assert len(mesh.vertices) == n * VERTS_PER_CAMERA + 6
    assert len(mesh.faces) == n * FACES_PER_CAMERA + 8
    V = np.asarray(mesh.vertices)
    cols = np.asarray(mesh.visual.vertex_colors)[:, :3]
    expect = camera_colours(n)
    C = expected_centres(n)
    for i in range(n):
        P = V[i * VERTS_PER_CAMERA:(i + 1) * VERTS_PER_CAMERA]
        assert np.allclose(P[0], C[i], atol=1e-5)  # apex at the camera centre
        rect_centre = P[1:5].mean(0)
        axis = (rect_centre - P[0]) / 0.5
        assert np.allclose(axis, -C[i] / RADIUS, atol=1e-5)  # looks at the origin, depth = scale
        width = np.linalg.norm(P[2] - P[1])
        height = np.linalg.norm(P[4] - P[1])
        assert width / height == pytest.approx(640 / 480, rel=1e-5)
        assert width == pytest.approx(0.5 * 640 / 500, rel=1e-5)
        up = P[7] - rect_centre
        assert up[2] > 0 and np.allclose(up[:2], 0, atol=1e-5)  # up marker towards world +Z
        assert np.all(cols[i * VERTS_PER_CAMERA:(i + 1) * VERTS_PER_CAMERA] == expect[i])
    assert len({tuple(c) for c in expect}) == n
    assert np.allclose(V[-6:].mean(0), 0, atol=1e-6)  # object-centre octahedron


def test_ply_default_scale_and_no_marker(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    cams = random_cameras(12)
    mesh = trimesh.load(write_ply(cams, tmp_path / "c.ply", centre_marker=False), process=False)
    assert len(mesh.vertices) == 12 * VERTS_PER_CAMERA
    assert len({tuple(c) for c in camera_colours(12)}) == 12


# -- transforms.json ---------------------------------------------------------------------------


def test_transforms_json_geometry(tmp_path):
    cams = circle_cameras()
    p = write_transforms(cams, tmp_path / "transforms.json")
    doc = json.loads(p.read_text())
    assert doc["camera_model"] == "OPENCV"
    assert doc["fl_x"] == doc["fl_y"] == 500.0 and (doc["cx"], doc["cy"]) == (320.0, 240.0)
    assert (doc["w"], doc["h"]) == (640, 480) and doc["k1"] == doc["p2"] == 0.0
    C = expected_centres()
    for i, fr in enumerate(doc["frames"]):
        assert fr["file_path"] == f"images/view_{i}.jpg"
        M = np.array(fr["transform_matrix"])
        assert M.shape == (4, 4) and np.allclose(M[3], [0, 0, 0, 1])
        assert np.allclose(M[:3, 3], C[i])
        assert np.allclose(-M[:3, 2], -C[i] / RADIUS)  # OpenGL -Z is the viewing direction
        assert np.allclose(M[:3, 1], [0, 0, 1])  # OpenGL +Y is image up = world +Z


def test_transforms_json_per_frame_intrinsics_and_images_root(tmp_path):
    cams = random_cameras(3)
    (tmp_path / "out").mkdir()
    p = write_transforms(cams, tmp_path / "out" / "transforms.json", images_root=tmp_path / "ph")
    doc = json.loads(p.read_text())
    assert "fl_x" not in doc
    for i, fr in enumerate(doc["frames"]):
        assert fr["file_path"] == f"../ph/{cams.names[i]}"
        assert fr["w"] == cams.width[i] and fr["fl_x"] == pytest.approx(cams.focal[i])
        M = np.array(fr["transform_matrix"])
        assert np.allclose(M[:3, 3], cams.centres()[i])
        assert np.allclose(-M[:3, 2], cams.R[i, 2])


# -- PNG and HTML ------------------------------------------------------------------------------


def test_plot_png_opens(tmp_path):
    thumbs = {"view_1.jpg": np.full((20, 30, 3), 200, np.uint8)}
    p = write_plot(circle_cameras(), tmp_path / "cams.png", thumbnails=thumbs, dpi=60)
    with Image.open(p) as im:
        im.verify()
    with Image.open(p) as im:
        assert im.format == "PNG" and im.width > 200


def test_html_is_self_contained(tmp_path):
    cams = circle_cameras()
    cams.names[0] = "</script><b>x.jpg"
    p = write_html(cams, tmp_path / "cams.html")
    text = p.read_text()
    assert text.startswith("<!DOCTYPE html>")
    assert "http://" not in text and "https://" not in text and "<script src" not in text
    assert text.count("</script>") == 2  # the data block cannot close its script early
    payload = text.split('type="application/json">')[1].split("</script>")[0]
    data = json.loads(payload)
    assert [c["name"] for c in data["cams"]] == cams.names
    pts = np.array(data["cams"][1]["points"])
    C1 = expected_centres()[1]
    assert np.allclose(pts[0], [C1[0], C1[2], -C1[1]], atol=1e-6)  # plot axes (x, z, -y)


def _page_data(path: Path) -> dict:
    text = path.read_text()
    return json.loads(text.split('type="application/json">')[1].split("</script>")[0])


def test_html_truth_is_aligned_by_one_rotation_about_the_centre(tmp_path):
    """Ground truth in another world frame (rotated about the object centre), one camera 20°
    off: the others' errors stay small, that one's is 20°; the pairs it is in have 20° of
    relative error (Acc@15 20 / 30 pairs short, Acc@30 all); exact truth lands on the frusta."""
    cams = circle_cameras(6)
    Q = Rotation.from_euler("xyz", [30, -50, 70], degrees=True).as_matrix()
    truth = {n: R @ Q for n, R in zip(cams.names, cams.R, strict=True)}
    truth[cams.names[2]] = Rotation.from_euler("y", 20, degrees=True).as_matrix() @ truth[
        cams.names[2]]
    data = viewer_data(cams, inputs=PageInputs(truth=truth))
    errors = [c["error"] for c in data["cams"]]
    assert errors[2] == pytest.approx(20.0, abs=4.0)
    assert max(errors[:2] + errors[3:]) < 4.0  # the one rotation is pulled a little by camera 2
    assert data["acc"] == {15: pytest.approx(20 / 30), 30: 1.0}
    exact = viewer_data(cams, inputs=PageInputs(truth={n: truth[n] for n in cams.names[:2]}))
    for c in exact["cams"][:2]:
        assert np.allclose(c["truth"], c["points"], atol=1e-5) and c["error"] < 1e-3
    assert "truth" not in exact["cams"][3] and exact["acc"][30] == 1.0


def test_html_page_for_100_photos_with_points_stays_under_10_mb(tmp_path):
    """The worst case for JPEG (noise photos at the default 256 px) and more points than the
    page draws: 100 photos and 80,000 points stay under 10 MB; the points are cut to 50,000."""
    rng = np.random.default_rng(0)
    cams = circle_cameras(100)
    thumbs = {n: rng.integers(0, 256, (192, 256, 3), dtype=np.uint8) for n in cams.names}
    cloud = (rng.normal(size=(80_000, 3)), rng.integers(0, 256, (80_000, 3), dtype=np.uint8))
    p = write_html(cams, tmp_path / "big.html", inputs=PageInputs(thumbnails=thumbs, cloud=cloud))
    assert p.stat().st_size < 10 * 2**20
    data = _page_data(p)
    assert data["cloud"]["dropped"] == 30_000
    xyz = np.frombuffer(base64.b64decode(data["cloud"]["xyz"]), "<f4").reshape(-1, 3)
    assert xyz.shape == (50_000, 3) and len(base64.b64decode(data["cloud"]["rgb"])) == 150_000
    assert all(c["thumb"].startswith("data:image/jpeg;base64,") for c in data["cams"])


def test_html_shows_where_each_camera_came_from(tmp_path):
    """The per-image source and translation of cams.json reach the page; the box source has
    its own key, as in cams.json."""
    cams = circle_cameras(3)
    fields = {"view_0.jpg": {"source": "reconstruction", "translation": "reconstruction"},
              "view_1.jpg": {"source": "learned", "translation": "object-facing"}}
    boxes = {"view_1.jpg": ([64.0, 48.0, 320.0, 240.0], "masks")}
    data = viewer_data(cams, inputs=PageInputs(fields=fields, boxes=boxes, focal_source="exif"))
    got = [(c["source"], c["translation"], c.get("box_source")) for c in data["cams"]]
    assert got == [("reconstruction", "reconstruction", None),
                   ("learned", "object-facing", "masks"), (None, None, None)]
    assert data["cams"][1]["box"] == [0.1, 0.1, 0.5, 0.5]
    assert data["focal"] == "500.0 px (EXIF)" and data["acc"] is None and data["cloud"] is None
