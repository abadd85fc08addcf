"""Dense correspondence labels from rendered depth, on objects whose geometry is known."""

import math

import numpy as np
import pytest
import trimesh

from relpose_cli.synthetic.correspondences import backproject, correspondences, sample_depth
from relpose_cli.synthetic.render import Camera, Lights, Part, RenderObject, get_renderer

SIZE, F, DIST = 128, 150.0, 3.0


def _renderer():
    try:
        return get_renderer()
    except Exception as e:  # noqa: BLE001 - no headless GL on this machine
        pytest.skip(f"no renderer: {e}")


def _look_at(azimuth_deg: float, elevation_deg: float = 20.0) -> Camera:
    """Camera at distance DIST looking at the origin, +Z of the world up."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    C = DIST * np.array([math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)])
    z = -C / np.linalg.norm(C)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return Camera(R, -R @ C, F, F, SIZE / 2, SIZE / 2, SIZE, SIZE)


def _view(obj: RenderObject, cam: Camera) -> np.ndarray:
    lights = Lights(np.array([[0.0, 0.0, 1.0]]), np.ones((1, 3)))
    _, alpha, depth = _renderer().render(obj, cam, lights, with_depth=True)
    assert np.isfinite(depth[alpha > 0.99]).all()
    return depth


def _sphere() -> RenderObject:
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    return RenderObject([Part(np.asarray(m.vertices, np.float64),
                              np.asarray(m.vertex_normals, np.float64),
                              np.asarray(m.faces, np.int64))], "sphere")


def _facing(X: np.ndarray, cam: Camera) -> np.ndarray:
    """Cosine between the unit sphere's normal at X (M, 3) and the direction to the camera."""
    to_cam = -cam.R.T @ cam.t - X
    return np.einsum("md,md->m", X, to_cam) / np.linalg.norm(to_cam, axis=1)


def test_depth_backprojects_onto_the_sphere():
    cam = _look_at(30.0)
    depth = _view(_sphere(), cam)
    rows, cols = np.nonzero(np.isfinite(depth))
    X = backproject(depth, cam, np.stack([cols + 0.5, rows + 0.5], 1).astype(np.float64))
    assert len(X) > 3000
    assert np.abs(np.linalg.norm(X, axis=1) - 1.0).max() < 5e-3


@pytest.mark.parametrize("baseline", [0.0, 45.0, 90.0, 135.0, 180.0])
def test_sphere_correspondences_reproject_and_visibility_is_exact(baseline):
    obj = _sphere()
    cam_i, cam_j = _look_at(10.0), _look_at(10.0 + baseline)
    d_i, d_j = _view(obj, cam_i), _view(obj, cam_j)
    c = correspondences(d_i, cam_i, d_j, cam_j, stride=4)
    assert len(c.pixels_i) > 200
    facing_i, facing = _facing(c.points, cam_i), _facing(c.points, cam_j)
    # visible matches come back to where they started through view j's own depth, within a
    # pixel wherever the surface is not seen at a grazing angle (cos > 0.3) in either view
    frontal = c.visible & (np.minimum(facing_i, facing) > 0.3)
    back = backproject(d_j, cam_j, c.pixels_j[frontal])
    x = back @ cam_i.R.T + cam_i.t
    reproj = np.stack([F * x[:, 0] / x[:, 2] + SIZE / 2, F * x[:, 1] / x[:, 2] + SIZE / 2], 1)
    if baseline <= 90.0:
        assert frontal.sum() > 20
        assert np.linalg.norm(reproj - c.pixels_i[frontal], axis=1).max() < 1.0
    # a point of the unit sphere is seen from C where its normal X faces C; the test skips the
    # grazing band, where a pixel of depth error decides
    clear = np.abs(facing) > 0.15
    assert (c.visible[clear] == (facing[clear] > 0)).mean() > 0.98
    if baseline == 0.0:
        assert c.visible.all() and np.abs(c.pixels_j - c.pixels_i).max() < 1e-3
    if baseline == 180.0:
        assert c.visible.mean() < 0.15


def test_self_occlusion_on_a_procedural_object():
    from relpose_cli.synthetic.procedural import build

    obj = build("mug", 3)
    cam_i, cam_j = _look_at(0.0), _look_at(100.0)
    d_i, d_j = _view(obj, cam_i), _view(obj, cam_j)
    c = correspondences(d_i, cam_i, d_j, cam_j, stride=4)
    assert 0.05 < c.visible.mean() < 0.95
    back = backproject(d_j, cam_j, c.pixels_j[c.visible])
    assert np.percentile(np.linalg.norm(back - c.points[c.visible], axis=1), 95) < 0.02
    # a hidden match that lands on the object in view j lies behind what view j sees there
    inside = ~c.visible & np.isfinite(c.pixels_j).all(1) & (c.pixels_j >= 0).all(1) \
        & (c.pixels_j < SIZE).all(1)
    z_j = (c.points[inside] @ cam_j.R.T + cam_j.t)[:, 2]
    seen = sample_depth(d_j, c.pixels_j[inside])
    on_object = np.isfinite(seen)
    assert on_object.sum() > 50 and (seen[on_object] < z_j[on_object]).mean() > 0.95


@pytest.mark.parametrize("category", ["mug", "chair"])
def test_rendered_sequence_crops_carry_depth_and_cameras(category):
    """render_views(return_depth=True): crop depth + crop cameras give consistent labels."""
    from relpose_cli.synthetic.procedural import procedural_spec
    from relpose_cli.synthetic.sequences import render_views

    _renderer()
    rng = np.random.default_rng(3)
    imgs, R, depths, cams = render_views(procedural_spec(category, 2), 4, rng, image_size=96,
                                         mode="sphere", realism=0.0, return_depth=True)
    assert depths.shape == (4, 96, 96) and len(cams) == 4
    for v in range(4):
        assert np.allclose(cams[v].R, R[v]) and cams[v].width == 96
        rows, cols = np.nonzero(np.isfinite(depths[v]))
        X = backproject(depths[v], cams[v], np.stack([cols + 0.5, rows + 0.5], 1) * 1.0)
        assert 0.05 < len(X) / 96**2 < 0.9
        assert np.linalg.norm(X, axis=1).max() < 1.03  # every object fits the unit sphere
    # the view that shares most with view 0: its depth puts the matches where view 0 saw them,
    # within about a crop pixel (~0.03 here; more only at grazing angles)
    pairs = [correspondences(depths[0], cams[0], depths[j], cams[j], stride=4) for j in (1, 2, 3)]
    k = int(np.argmax([p.visible.sum() for p in pairs]))
    c = pairs[k]
    assert c.visible.sum() > 50
    back = backproject(depths[k + 1], cams[k + 1], c.pixels_j[c.visible])
    err = np.linalg.norm(back - c.points[c.visible], axis=1)
    assert np.median(err) < 0.015 and np.percentile(err, 90) < 0.03


def test_cache_with_depth_gives_labels_for_any_two_views(tmp_path):
    from relpose_cli.errors import RelposeError
    from relpose_cli.synthetic.procedural import procedural_spec
    from relpose_cli.synthetic.sequences import build_cache, shard_views

    _renderer()
    objs = [procedural_spec("toy_car", 1)]
    (path,) = build_cache(tmp_path / "d", n_sequences=1, views_per_seq=3, image_size=64,
                          objects=objs, quiet=True, depth=True, realism=0.0)
    depth, cams = shard_views(path, 0)
    assert depth.shape == (3, 64, 64) and np.isfinite(depth).mean() > 0.05
    c = correspondences(depth[0], cams[0], depth[1], cams[1], stride=4)
    assert len(c.pixels_i) > 10 and c.visible.dtype == bool
    (plain,) = build_cache(tmp_path / "p", n_sequences=1, views_per_seq=3, image_size=64,
                           objects=objs, quiet=True)
    with pytest.raises(RelposeError, match="--depth"):
        shard_views(plain, 0)
