"""Scenes the tests render with the project's own procedural textures: a walk-around capture."""

from __future__ import annotations

import numpy as np


def look_at(centre: np.ndarray) -> np.ndarray:
    """R_cam_from_world of a camera at `centre` looking at the origin, +Z up."""
    from relpose_cli.synthetic.viewpoints import look_at_np

    return look_at_np(centre, np.array([0.0, 0.0, 1.0]))


def room_scene():
    """A textured box (the object, at the origin) in a textured cylindrical room with a floor."""
    import trimesh

    from relpose_cli.synthetic.render import MODE_TRIPLANAR, Part, RenderObject
    from relpose_cli.synthetic.textures import tex_label

    rng = np.random.default_rng(0)

    def tiles(n: int) -> np.ndarray:
        return np.concatenate([np.concatenate([tex_label(rng, 96) for _ in range(n)], 1)
                               for _ in range(n)], 0)

    def part(mesh, texture, scale):
        return Part(np.asarray(mesh.vertices, np.float32),
                    np.asarray(mesh.vertex_normals, np.float32),
                    np.asarray(mesh.faces, np.int32), mode=MODE_TRIPLANAR, base_color=(1, 1, 1),
                    texture=texture, tex_scale=(scale, scale), specular=0.05)

    box = trimesh.creation.box((0.9, 0.7, 1.1))
    room = trimesh.creation.cylinder(radius=4.5, height=5.0, sections=64)
    room.vertices[:, 2] += 1.2
    floor = trimesh.creation.box((9, 9, 0.1), transform=trimesh.transformations.
                                 translation_matrix([0, 0, -0.6]))
    return RenderObject([part(box, tiles(3), 1.0), part(room, tiles(6), 0.2),
                         part(floor, tiles(6), 0.2)], "room")


def _quad(corner, u, v, texture):
    """A textured rectangle: corner + a u + b v for a, b in [0, 1], its own texture (UV)."""
    from relpose_cli.synthetic.render import MODE_UV, Part

    corner, u, v = (np.asarray(x, np.float32) for x in (corner, u, v))
    pos = np.stack([corner, corner + u, corner + u + v, corner + v])
    normal = np.cross(u, v)
    normal = normal / np.linalg.norm(normal)
    return Part(pos, np.tile(normal, (4, 1)).astype(np.float32),
                np.array([[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]], np.int32), mode=MODE_UV,
                base_color=(1, 1, 1), uv=np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32),
                texture=texture, specular=0.05)


def faces_scene():
    """A box whose six faces, the floor and four walls each carry their own texture (no two
    surfaces alike, unlike `room_scene`'s triplanar tiles, which repeat across the faces)."""
    from relpose_cli.synthetic.render import RenderObject
    from relpose_cli.synthetic.textures import tex_label

    rng = np.random.default_rng(1)

    def tiles(n: int) -> np.ndarray:
        return np.concatenate([np.concatenate([tex_label(rng, 96) for _ in range(n)], 1)
                               for _ in range(n)], 0)

    a, b, c = 0.45, 0.35, 0.55  # the box's half sizes
    parts = [_quad((a, -b, -c), (0, 2 * b, 0), (0, 0, 2 * c), tiles(3)),
             _quad((-a, b, -c), (0, -2 * b, 0), (0, 0, 2 * c), tiles(3)),
             _quad((a, b, -c), (-2 * a, 0, 0), (0, 0, 2 * c), tiles(3)),
             _quad((-a, -b, -c), (2 * a, 0, 0), (0, 0, 2 * c), tiles(3)),
             _quad((-a, -b, c), (2 * a, 0, 0), (0, 2 * b, 0), tiles(3)),
             _quad((-4, -4, -c), (8, 0, 0), (0, 8, 0), tiles(8))]
    for k in range(4):  # walls 4 units out, each facing the box
        t = k * np.pi / 2
        d, side = np.array([np.cos(t), np.sin(t), 0]), np.array([-np.sin(t), np.cos(t), 0])
        parts.append(_quad(4 * d - 4 * side + (0, 0, -c), 8 * side, (0, 0, 4), tiles(6)))
    return RenderObject(parts, "faces")


def render_walk(folder, views: int, width: int, height: int, focal: float, distance: float,
                step_deg: float, elevation_deg, scene=None, azimuths=None
                ) -> tuple[list[str], np.ndarray, np.ndarray]:
    """`views` views of `room_scene` (or `scene()`) walking around the box, `step_deg` apart
    in azimuth (or at `azimuths`, degrees) at elevation_deg(k) degrees, saved as
    folder/view_K.png -> (names,
    R (V, 3, 3), t (V, 3)); skips the test without headless GL."""
    import math

    import pytest
    from PIL import Image

    try:
        from relpose_cli.synthetic.render import Camera, Lights, get_renderer

        renderer = get_renderer()
        scene = (scene or room_scene)()
    except Exception as e:  # noqa: BLE001 - no headless GL here
        pytest.skip(f"cannot render: {e}")
    names, Rs, ts = [], [], []
    for k in range(views):
        az = math.radians(step_deg * k if azimuths is None else azimuths[k])
        el = math.radians(elevation_deg(k))
        C = distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                 math.sin(el)])
        R = look_at(C)
        cam = Camera(R, -R @ C, focal, focal, width / 2, height / 2, width, height)
        rgb, _ = renderer.render(scene, cam, Lights(np.array([[0.3, 0.2, 0.93]]),
                                                    np.ones((1, 3)), np.full(3, 0.45)))
        names.append(f"view_{k}.png")
        Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8)).save(folder / names[-1])
        Rs.append(R)
        ts.append(-R @ C)
    return names, np.stack(Rs), np.stack(ts)


def hide_module(monkeypatch, module: str) -> None:
    """Make `import module` raise ImportError for the rest of the test."""
    import builtins

    real_import = builtins.__import__

    def hidden(name, *args, **kwargs):
        if name == module:
            raise ImportError(f"no {module}")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", hidden)
