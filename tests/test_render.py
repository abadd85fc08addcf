"""The renderer follows the OpenCV camera convention (x_cam = R X + t, +Y down, +Z forward)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from relpose_cli.synthetic.render import Camera, Lights, Part, RenderObject, get_renderer
from relpose_cli.synthetic.viewpoints import look_at_np


def _cube(centre, size, colour) -> Part:
    m = trimesh.creation.box((size, size, size))
    m.apply_translation(centre)
    return Part(np.asarray(m.vertices, np.float32), np.asarray(m.vertex_normals, np.float32),
                np.asarray(m.faces, np.int32), base_color=colour, specular=0.0)


def _flat_lights() -> Lights:
    return Lights(np.zeros((0, 3)), np.zeros((0, 3)), np.ones(3))  # ambient only: albedo


@pytest.fixture(scope="module")
def renderer():
    return get_renderer()


def test_mask_matches_projection_identity(renderer) -> None:
    part = _cube((0.3, -0.2, 0.1), 0.4, (1.0, 0.0, 0.0))
    cam = Camera(np.eye(3), np.array([0, 0, 3.0]), 200, 200, 60, 50, 160, 120)
    rgb, alpha = renderer.render(RenderObject([part]), cam, _flat_lights())
    assert rgb.shape == (120, 160, 3) and alpha.shape == (120, 160)
    ys, xs = np.nonzero(alpha > 0.5)
    uv = cam.project(part.positions.astype(np.float64))
    # pixel i covers [i, i+1): covered pixel centres lie inside the projected extent
    assert abs(xs.min() - uv[:, 0].min()) <= 1 and abs(xs.max() + 1 - uv[:, 0].max()) <= 1
    assert abs(ys.min() - uv[:, 1].min()) <= 1 and abs(ys.max() + 1 - uv[:, 1].max()) <= 1


def test_two_cubes_land_where_opencv_projects_them(renderer) -> None:
    """A red cube on +X and a blue one on +Z, seen from a generic camera: handedness check."""
    red = _cube((0.6, 0.0, 0.0), 0.3, (1.0, 0.0, 0.0))
    blue = _cube((0.0, 0.0, 0.6), 0.3, (0.0, 0.0, 1.0))
    centre = np.array([2.0, -2.5, 1.5])
    R = look_at_np(centre, np.array([0.0, 0.0, 1.0]))
    cam = Camera(R, -R @ centre, 150, 140, 70, 58, 144, 120)
    rgb, _ = renderer.render(RenderObject([red, blue]), cam, _flat_lights())
    for colour, c3d in ((0, red), (2, blue)):
        sel = (rgb[..., colour] > 200) & (rgb[..., 2 - colour] < 50)
        ys, xs = np.nonzero(sel)
        assert len(xs) > 30
        expect = cam.project(c3d.positions.astype(np.float64).mean(0, keepdims=True))[0]
        got = np.array([xs.mean() + 0.5, ys.mean() + 0.5])
        assert np.linalg.norm(got - expect) < 2.5, (colour, got, expect)
    # world up (+Z, the blue cube) appears above the origin in the image (OpenCV +Y is down)
    origin = cam.project(np.zeros((1, 3)))[0]
    assert cam.project(np.array([[0.0, 0.0, 0.6]]))[0, 1] < origin[1]


def test_behind_camera_is_not_drawn(renderer) -> None:
    part = _cube((0.0, 0.0, -3.0), 0.5, (1.0, 1.0, 1.0))
    cam = Camera(np.eye(3), np.zeros(3), 100, 100, 32, 32, 64, 64)
    _, alpha = renderer.render(RenderObject([part]), cam, _flat_lights())
    assert alpha.max() == 0.0


def test_texture_orientation(renderer) -> None:
    """A UV-textured quad facing the camera shows the image upright (row 0 on top)."""
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:4] = (255, 0, 0)  # top half red
    tex[4:] = (0, 255, 0)  # bottom half green
    # quad in the plane z = 0, world +Y up; camera on +Z looking down -Z with up = +Y
    pos = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)  # v = 0 at the bottom (OBJ)
    part = Part(pos, np.tile([0, 0, 1.0], (4, 1)).astype(np.float32),
                np.array([[0, 1, 2], [0, 2, 3]], np.int32), mode=1, uv=uv, texture=tex,
                base_color=(1, 1, 1), specular=0.0)
    centre = np.array([0.0, 0.0, 3.0])
    R = look_at_np(centre, np.array([0.0, 1.0, 0.0]))
    cam = Camera(R, -R @ centre, 40, 40, 32, 32, 64, 64)
    rgb, _ = renderer.render(RenderObject([part]), cam, _flat_lights())
    assert rgb[24, 32, 0] > 200 and rgb[24, 32, 1] < 50  # upper half red
    assert rgb[40, 32, 1] > 200 and rgb[40, 32, 0] < 50  # lower half green
