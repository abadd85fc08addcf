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




def render_walk(folder, views: int, width: int, height: int, focal: float, distance: float,
                step_deg: float, elevation_deg) -> tuple[list[str], np.ndarray, np.ndarray]:
    """`views` views of `room_scene` walking around the box, `step_deg` apart in azimuth at
    elevation_deg(k) degrees, saved as folder/view_K.png -> (names, R (V, 3, 3), t (V, 3));
    skips the test without headless GL."""
    import math

    import pytest
    from PIL import Image

    try:
        from relpose_cli.synthetic.render import Camera, Lights, get_renderer

        renderer = get_renderer()
        scene = room_scene()
    except Exception as e:  # noqa: BLE001 - no headless GL here
        pytest.skip(f"cannot render: {e}")
    names, Rs, ts = [], [], []
    for k in range(views):
        az, el = math.radians(step_deg * k), math.radians(elevation_deg(k))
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
