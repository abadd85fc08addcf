"""The object catalogue: every renderable object, its split, and building it for the renderer.

Procedural objects (`procedural`) and the shared meshes (`meshes`) are listed as `ObjectSpec`s,
split by object with held-out categories (`list_objects`), and turned into a `RenderObject` by
`load_object`.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from relpose_cli.synthetic.meshes import list_mesh_specs, load_mesh
from relpose_cli.synthetic.procedural import CATEGORIES, build, procedural_spec
from relpose_cli.synthetic.render import RenderObject
from relpose_cli.synthetic.spec import ObjectSpec


def load_object(spec: ObjectSpec) -> RenderObject:
    """Build (procedural) or load (mesh) the object of `spec`; both are cached per process."""
    if spec.source == "procedural":
        return build(spec.category, spec.seed)
    return load_mesh(spec)


HELD_OUT_PROCEDURAL = 3
HELD_OUT_MESH = 2


def list_objects(
    seed: int = 0, n_train: int = 300, n_val: int = 8, n_test: int = 16,
    shared: str | Path | None = None,
) -> dict[str, list[ObjectSpec]]:
    """Object splits: keys "train", "val", "test", "test_categories" (see `_list_objects`)."""
    key = None if shared is None else str(shared)
    cached = _list_objects(seed, n_train, n_val, n_test, key)
    return {k: list(v) for k, v in cached.items()}


@functools.lru_cache(maxsize=8)
def _list_objects(
    seed: int, n_train: int, n_val: int, n_test: int, shared: str | None
) -> dict[str, tuple[ObjectSpec, ...]]:
    """Object splits: keys "train", "val", "test", "test_categories".

    Rule (reproducible from `seed`): with rng = default_rng(seed),
    - 3 procedural categories (never ball, can, box or mug, which carry the symmetry cases) and
      2 mesh categories with at least 3 objects are held out entirely -> "test_categories";
    - every other procedural category gets instance seeds 0..n_train-1 (train),
      100000.. (val, n_val) and 200000.. (test, n_test): disjoint instances of the same category;
      held-out categories contribute n_test instances each to "test_categories";
    - the objects of every other mesh category are shuffled; 10 % go to val and 10 % to test
      (at least one each when the category has ≥ 5 objects), the rest to train.
    """
    rng = np.random.default_rng(seed)
    protected = {"ball", "can", "box", "mug"}
    proc = sorted(CATEGORIES)
    eligible = [c for c in proc if c not in protected]
    held_proc = set(rng.choice(eligible, HELD_OUT_PROCEDURAL, replace=False).tolist())
    out: dict[str, list[ObjectSpec]] = {"train": [], "val": [], "test": [], "test_categories": []}
    for c in proc:
        if c in held_proc:
            out["test_categories"] += [procedural_spec(c, s) for s in range(n_test)]
            continue
        out["train"] += [procedural_spec(c, s) for s in range(n_train)]
        out["val"] += [procedural_spec(c, 100000 + s) for s in range(n_val)]
        out["test"] += [procedural_spec(c, 200000 + s) for s in range(n_test)]
    meshes = list_mesh_specs(shared)
    by_cat: dict[str, list[ObjectSpec]] = {}
    for m in meshes:
        by_cat.setdefault(m.category, []).append(m)
    cats = sorted(by_cat)
    big = [c for c in cats if len(by_cat[c]) >= 3]
    held_mesh = set(rng.choice(big, min(HELD_OUT_MESH, len(big)), replace=False).tolist()) \
        if big else set()
    for c in cats:
        objs = sorted(by_cat[c], key=lambda s: s.name)
        if c in held_mesh:
            out["test_categories"] += objs
            continue
        order = rng.permutation(len(objs))
        objs = [objs[i] for i in order]
        n = len(objs)
        k = max(1, round(0.1 * n)) if n >= 5 else 0
        out["val"] += objs[:k]
        out["test"] += objs[k:2 * k]
        out["train"] += objs[2 * k:]
    return {k: tuple(v) for k, v in out.items()}
