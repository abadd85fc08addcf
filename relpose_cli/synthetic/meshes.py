"""Real textured meshes from the shared data folder, loaded at run time (never copied).

The shared folder is `$RELPOSE_SHARED` (default `../shared` beside the repository root); its
`meshes/` holds plain folders and two archives (`gso.tar.xz`, `ycb.tar.xz`) that are unpacked
once into `$RELPOSE_CACHE/meshes` (default `~/.cache/relpose/meshes`). Without the folder only
procedural objects exist. Every mesh is turned z-up, centred (bounding-box centre at 0) and
scaled into the unit sphere. Texture images follow the OpenGL / OBJ convention (v = 0 is the
bottom row). Untextured meshes get a random material colour or procedural texture (seeded by
name). Categories come from the collection and name keywords (see `_category`); symmetry labels
of meshes are approximate (round dishes and pots "inf", square ones "4", the rest "none").
"""

from __future__ import annotations

import functools
import hashlib
import os
import tarfile
from pathlib import Path

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.log import logger
from relpose_cli.synthetic.render import (
    MODE_SOLID,
    MODE_TRIPLANAR,
    MODE_UV,
    Part,
    RenderObject,
)
from relpose_cli.synthetic.spec import ObjectSpec
from relpose_cli.synthetic.textures import ASYM_TEXTURES, random_color

REPO_ROOT = Path(__file__).resolve().parents[2]
ARCHIVES = ("ycb", "gso")
MAX_TEXTURE = 512


def shared_dir() -> Path:
    """The shared data folder: $RELPOSE_SHARED or ../shared relative to the repository root."""
    env = os.environ.get("RELPOSE_SHARED")
    return Path(env) if env else (REPO_ROOT.parent / "shared")


def cache_dir() -> Path:
    """Where archives are unpacked: $RELPOSE_CACHE/meshes or ~/.cache/relpose/meshes."""
    env = os.environ.get("RELPOSE_CACHE")
    return (Path(env) if env else Path.home() / ".cache" / "relpose") / "meshes"


def unpack_archives(meshes: Path, dest: Path | None = None) -> Path:
    """Unpack gso/ycb archives once into `dest` (marker files `.<name>.done`); returns dest."""
    dest = dest or cache_dir()
    for name in ARCHIVES:
        arc = meshes / f"{name}.tar.xz"
        if not arc.exists() or (dest / f".{name}.done").exists():
            continue
        dest.mkdir(parents=True, exist_ok=True)
        logger.info("unpacking %s into %s (once)", arc, dest)
        with tarfile.open(arc, "r:xz") as tf:
            tf.extractall(dest, filter="data")
        (dest / f".{name}.done").touch()
    return dest


_YCB = {
    "fruit": ("food_", "plastic_apple", "plastic_banana"),
    "tools": ("screwdriver", "clamp", "marker", "scissors"),
    "cutlery": ("fork", "knife", "spoon"),
    "dish": ("bowl", "plate"),
}
_GSO = [  # first matching keyword set wins
    ("gso_ink_cartridge", ("ink_cartridge", "cartridge")),
    ("gso_shoe", ("shoe", "boot", "sneaker", "heel", "slipper", "sandal", "loafer", "_lo_")),
    ("gso_dish_pot", ("pot", "saucer", "plate", "bowl", "planter", "urn", "cup", "mug", "dish",
                      "pan", "container")),
    ("gso_electronics", ("motherboard", "router", "speaker", "headset", "keyboard", "tablet",
                         "hard_drive", "nintendo_2ds", "3dsxl", "mouse", "charger", "camera")),
    ("gso_game_media", ("game", "dvd", "nintendo", "wii", "edition", "book", "season", "disc",
                        "card", "puzzle", "scrabble", "monopoly", "clue")),
    ("gso_toy", ("lego", "toy", "melissa", "fisher", "dollhouse", "plush", "animal", "shape",
                 "sorting", "sorter", "fraction", "train", "truck", "car", "airplane", "dino")),
    ("gso_care_bottle", ("perricone", "supplement", "jarro", "dophilus", "vitamin", "capsule",
                         "cream", "serum", "lotion", "shampoo", "conditioner", "oil", "gel",
                         "cleanser", "moisturizer", "coq10", "lutein", "krill", "same_")),
    ("gso_food_box", ("candy", "snack", "chocolate", "nescafe", "coffee", "pepsi", "soda",
                      "cookie", "pack", "box", "oz", "nestle", "crayon", "crayola")),
]


def _category(collection: str, name: str) -> str:
    n = name.lower()
    if collection == "ycb":
        for cat, keys in _YCB.items():
            if any(k in n for k in keys):
                return f"ycb_{cat}"
        return "ycb_misc"
    if collection == "gso":
        for cat, keys in _GSO:
            if any(k in n for k in keys):
                return cat
        return "gso_misc"
    fixed = {
        "armchair": "furniture", "pizza": "food", "bob": "toy_figure",
        "CesiumMilkTruck": "vehicle", "fuze": "bottle_mesh", "soccerball": "ball_mesh",
        "teddy2_VHACD_CHs": "toy_figure", "chair_model_trimesh": "furniture",
        "stanford_armadillo_instantngp": "figurine", "stanford_bunny_instantngp": "figurine",
        "teapot_pytorch3d": "kitchenware",
    }
    if collection == "polyhaven":
        return "furniture"
    if collection == "random_urdfs":
        return "random_shape"
    return fixed.get(name, collection)


def _symmetry(category: str, name: str) -> str:
    n = name.lower()
    if category in ("ycb_dish", "gso_dish_pot"):
        return "4" if ("quadra" in n or "_sq" in n or "square" in n) else "inf"
    if category == "ball_mesh":
        return "none"  # the soccer ball texture breaks the symmetry
    return "none"


@functools.lru_cache(maxsize=4)
def list_mesh_specs(shared: str | Path | None = None) -> list[ObjectSpec]:
    """ObjectSpecs of every mesh found (empty without the shared folder), sorted by name."""
    root = Path(shared) if shared is not None else shared_dir()
    meshes = root / "meshes"
    if not meshes.is_dir():
        logger.info("no shared meshes at %s: procedural objects only", meshes)
        return []
    specs: list[ObjectSpec] = []

    def add(collection: str, name: str, path: Path, up: str) -> None:
        cat = _category(collection, name)
        specs.append(ObjectSpec(name=f"{collection}/{name}", category=cat,
                                symmetry=_symmetry(cat, name), source=collection,
                                path=str(path), up=up))

    try:
        cache = unpack_archives(meshes)
    except (OSError, tarfile.TarError) as e:
        logger.warning("cannot unpack mesh archives (%s); using the plain folders only", e)
        cache = None
    if cache is not None:
        for coll in ARCHIVES:
            base = cache / coll
            if not base.is_dir():
                continue
            for d in sorted(p for p in base.iterdir() if p.is_dir()):
                objs = sorted(d.glob("*.obj"))
                if objs:
                    add(coll, d.name, objs[0], "z")
    for p in sorted((meshes / "polyhaven").glob("*.gltf")):
        add("polyhaven", p.stem.removesuffix("_1k"), p, "y")  # glTF is y-up
    for p in sorted((meshes / "kaolin").glob("*.obj")):
        add("kaolin", p.stem, p, "y")
    for p in sorted((meshes / "keenan_crane").glob("*/*.obj")):
        add("keenan_crane", p.parent.name, p, "y")
    for p in sorted((meshes / "trimesh_samples").glob("*")):
        if p.suffix in (".glb", ".obj"):
            add("trimesh_samples", p.stem, p, "z" if p.stem == "fuze" else "y")
    for p in sorted((meshes / "untextured").glob("*.obj")):
        add("untextured", p.stem, p, "y")
    for p in sorted((meshes / "pybullet").glob("*.obj")):
        add("pybullet", p.stem, p, "z")
    for p in sorted((meshes / "pybullet" / "random_urdfs").glob("*/*.obj")):
        add("random_urdfs", p.stem, p, "z")
    return specs


def _name_rng(name: str) -> np.random.Generator:
    digest = hashlib.sha256(name.encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _image(img) -> np.ndarray | None:
    """PIL image or array -> (H, W, 3) uint8, at most MAX_TEXTURE px."""
    if img is None:
        return None
    from PIL import Image

    if isinstance(img, np.ndarray):
        img = Image.fromarray(img)
    img = img.convert("RGB")
    if max(img.size) > MAX_TEXTURE:
        s = MAX_TEXTURE / max(img.size)
        img = img.resize((max(1, int(img.size[0] * s)), max(1, int(img.size[1] * s))))
    return np.asarray(img)


def _material(visual) -> tuple[np.ndarray | None, tuple[float, float, float] | None]:
    """(texture image or None, base colour or None) of a TextureVisuals material."""
    mat = getattr(visual, "material", None)
    if mat is None:
        return None, None
    img = getattr(mat, "image", None)
    if img is None:
        img = getattr(mat, "baseColorTexture", None)
    col = getattr(mat, "baseColorFactor", None)
    if col is None:
        col = getattr(mat, "diffuse", None)
    colour = None
    if col is not None:
        c = np.asarray(col, np.float64).reshape(-1)[:3]
        colour = tuple(float(v) for v in (c / 255.0 if c.max() > 1.0 else c))
    return _image(img), colour


def _geometry_parts(geom, rng: np.random.Generator) -> list[Part]:
    import trimesh

    if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
        return []
    vis = geom.visual
    kind = getattr(vis, "kind", None)
    faces = np.asarray(geom.faces, np.int32)
    pos = np.asarray(geom.vertices, np.float64)
    normals = np.asarray(geom.vertex_normals, np.float32)
    if kind == "texture":
        tex, colour = _material(vis)
        uv = getattr(vis, "uv", None)
        if tex is not None and uv is not None and len(uv) == len(pos):
            return [Part(pos, normals, faces, mode=MODE_UV, uv=np.asarray(uv, np.float32),
                         texture=tex, base_color=colour or (1.0, 1.0, 1.0), specular=0.1)]
        if colour is not None:
            return [Part(pos, normals, faces, base_color=colour, specular=0.1)]
    elif kind == "vertex":
        cols = np.asarray(vis.vertex_colors, np.float32)[:, :3] / 255.0
        return [Part(pos, normals, faces, colors=cols, base_color=(1.0, 1.0, 1.0), specular=0.1)]
    elif kind == "face":
        fc = np.asarray(vis.face_colors, np.float32)[:, :3] / 255.0
        corners = faces.reshape(-1)
        return [Part(pos[corners], normals[corners], np.arange(len(corners), dtype=np.int32)
                     .reshape(-1, 3), colors=np.repeat(fc, 3, 0), base_color=(1.0, 1.0, 1.0))]
    return [_untextured(pos, normals, faces, rng)]


def _untextured(pos, normals, faces, rng: np.random.Generator) -> Part:
    """A random material colour, or half the time a procedural triplanar texture."""

    if rng.random() < 0.5:
        tex = ASYM_TEXTURES[int(rng.integers(len(ASYM_TEXTURES)))](rng)
        return Part(pos, normals, faces, mode=MODE_TRIPLANAR, texture=tex, base_color=(1, 1, 1))
    return Part(pos, normals, faces, mode=MODE_SOLID,
                base_color=tuple(float(c) for c in random_color(rng)))


PROCESSED_VERSION = 1


def _processed_path(spec: ObjectSpec) -> Path:
    st = Path(spec.path).stat()
    key = f"{spec.path}|{st.st_size}|{st.st_mtime_ns}|{spec.up}|{spec.name}|{PROCESSED_VERSION}"
    digest = hashlib.sha256(key.encode()).hexdigest()[:20]
    return cache_dir().parent / "processed" / f"{digest}.npz"


def _save_processed(path: Path, obj: RenderObject) -> None:
    """Store the normalised parts so later processes skip trimesh parsing (best effort)."""
    import json

    from relpose_cli.io import atomic_path

    arrays: dict[str, np.ndarray] = {}
    meta = []
    for i, p in enumerate(obj.parts):
        arrays[f"pos{i}"], arrays[f"nrm{i}"], arrays[f"fac{i}"] = p.positions, p.normals, p.faces
        for key, val in (("uv", p.uv), ("col", p.colors), ("tex", p.texture)):
            if val is not None:
                arrays[f"{key}{i}"] = np.asarray(val)
        meta.append(dict(mode=p.mode, base_color=list(p.base_color), tex_scale=list(p.tex_scale),
                         specular=p.specular, shininess=p.shininess))
    arrays["meta"] = np.array(json.dumps(meta))
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
    except (OSError, RelposeError) as e:
        logger.debug("cannot cache processed mesh %s: %s", path, e)


def _load_processed(path: Path, name: str) -> RenderObject | None:
    import json

    try:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            parts = []
            for i, m in enumerate(meta):
                opt = {k: (z[f"{k}{i}"] if f"{k}{i}" in z else None) for k in ("uv", "col", "tex")}
                parts.append(Part(z[f"pos{i}"], z[f"nrm{i}"], z[f"fac{i}"], mode=int(m["mode"]),
                                  base_color=tuple(m["base_color"]), uv=opt["uv"],
                                  colors=opt["col"], texture=opt["tex"],
                                  tex_scale=tuple(m["tex_scale"]), specular=m["specular"],
                                  shininess=m["shininess"]))
    except (OSError, ValueError, KeyError):
        return None
    return RenderObject(parts, name)


@functools.cache
def load_mesh(spec: ObjectSpec) -> RenderObject:
    """Load a mesh ObjectSpec into a normalised, z-up RenderObject.

    Cached per process, and on disk (`<cache>/processed/*.npz`) across processes.
    """
    try:
        cached = _processed_path(spec)
    except OSError as e:
        raise RelposeError(f"cannot read mesh {spec.path}: {e.strerror}") from None
    if cached.exists():
        obj = _load_processed(cached, spec.name)
        if obj is not None:
            return obj
    obj = _load_mesh_file(spec)
    _save_processed(cached, obj)
    return obj


def _load_mesh_file(spec: ObjectSpec) -> RenderObject:
    """Parse the mesh file with trimesh, turn it z-up and normalise it into the unit sphere."""
    import trimesh

    try:
        loaded = trimesh.load(spec.path, process=False)
    except Exception as e:  # noqa: BLE001 - trimesh raises many types for bad files
        raise RelposeError(f"cannot load mesh {spec.path}: {e}") from None
    geoms = loaded.dump(concatenate=False) if isinstance(loaded, trimesh.Scene) else [loaded]
    rng = _name_rng(spec.name)
    parts: list[Part] = []
    for g in geoms:
        parts += _geometry_parts(g, rng)
    if not parts:
        raise RelposeError(f"mesh {spec.path} has no triangles")
    allv = np.concatenate([p.positions for p in parts], 0)
    if spec.up == "y":  # y-up -> z-up: rotate +90° about X
        rot = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    else:
        rot = np.eye(3)
    allv = allv @ rot.T
    centre = (allv.min(0) + allv.max(0)) / 2
    scale = 1.0 / max(np.linalg.norm(allv - centre, axis=1).max(), 1e-9)
    for p in parts:
        p.positions = ((p.positions @ rot.T - centre) * scale).astype(np.float32)
        p.normals = (np.asarray(p.normals, np.float64) @ rot.T).astype(np.float32)
    return RenderObject(parts, spec.name)
