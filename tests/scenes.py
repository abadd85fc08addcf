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


