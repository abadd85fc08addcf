"""Rendered multi-view training data with exact ground-truth rotations.

`render_views` renders one sequence of an object: cameras on a turntable-like band or the whole
sphere (`viewpoints`), looking at the object centre (the world origin), random lights and
backgrounds (`backgrounds`), then the same crop the inference pipeline applies (square box around
the object x U(1.1, 1.2), centre jitter +-0.07 of the box, resized to S) and camera-like
degradations (`crops`). Rotations are OpenCV R_cam_from_world of the full-frame camera; the crop
is a 2D operation on the image and does not change them.

`list_objects` splits objects reproducibly (rule in its docstring); `build_cache` writes
`.npz` shards so training never re-renders (`train.data.load_render_cache` reads them).

CLI: `python -m relpose_cli.synthetic.sequences --out cache/train --split train --sequences 2000`.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.log import logger
from relpose_cli.synthetic.backgrounds import Backdrop, photo_background_count, shadow_object
from relpose_cli.synthetic.crops import Degrade, crop_resize, jitter_box, mask_box
from relpose_cli.synthetic.objects import list_objects, load_object
from relpose_cli.synthetic.procedural import procedural_spec
from relpose_cli.synthetic.render import Camera, Lights, RenderObject, get_renderer
from relpose_cli.synthetic.spec import ObjectSpec
from relpose_cli.synthetic.viewpoints import frame_camera, sample_rotations

FRAME_FACTOR = 2.0  # full render frame side = FRAME_FACTOR * image_size (downsampling = AA)
SHARD_FORMAT = "relpose.synthetic/1"


def render_frame(
    obj: RenderObject, cam: Camera, lights: Lights, bg: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Render and composite over `bg` -> image (H, W, 3) float32 and alpha (H, W)."""
    rgb, alpha = get_renderer().render(obj, cam, lights)
    # MSAA resolves premultiplied colour (cleared to transparent black): over = rgb + bg (1 - a)
    img = rgb.astype(np.float32) + bg * (1.0 - alpha[..., None])
    return img, alpha


def render_views(
    obj: ObjectSpec | RenderObject,
    n_views: int,
    rng: np.random.Generator,
    image_size: int = 160,
    mode: str = "band",
    realism: float = 1.0,
    return_boxes: bool = False,
):
    """Render one sequence of `n_views` crops of `obj`.

    Returns images (V, S, S, 3) uint8 and R_cam_from_world (V, 3, 3) float64 (OpenCV; camera
    centres at distance d from the origin with t = (0, 0, d)). With `return_boxes`, also the
    square crop boxes (V, 4) in full-frame pixels and the full-frame cameras.
    `realism` scales the degradations (0 = clean renders).
    """
    ro = load_object(obj) if isinstance(obj, ObjectSpec) else obj
    frame = int(round(image_size * FRAME_FACTOR))
    Rs = sample_rotations(rng, n_views, mode)
    lights = Lights.random(rng)
    styles = ["plain", "gradient", "noise", "noise"]
    styles += ["photo"] * 4 if photo_background_count() else []
    backdrop = Backdrop(rng, frame, styles[int(rng.integers(len(styles)))])
    shadow = shadow_object(ro, lights.directions[0]) if rng.random() < 0.6 else None
    shadow_k = rng.uniform(0.25, 0.6)
    shadow_blur = frame * rng.uniform(0.01, 0.04)
    base_d = rng.uniform(2.0, 4.5)
    degrade = Degrade(rng, realism)
    images = np.empty((n_views, image_size, image_size, 3), np.uint8)
    boxes, cams = [], []
    for v in range(n_views):
        d = base_d * rng.uniform(0.9, 1.1)
        cam = frame_camera(Rs[v], d, frame, rng.uniform(0.55, 0.8))
        bg = backdrop.view(Rs[v])
        if shadow is not None and -Rs[v][2, 2] > 0.1:  # camera above the ground plane
            _, sa = get_renderer().render(shadow, cam, lights)
            sa = cv2.GaussianBlur(sa, (0, 0), shadow_blur)
            bg = bg * (1.0 - shadow_k * sa[..., None])
        img, alpha = render_frame(ro, cam, lights, bg)
        box = mask_box(alpha)
        if box is None:  # object outside the view: should not happen with look-at cameras
            box = np.array([0, 0, frame, frame], np.float64)
        sq = jitter_box(box, rng)
        crop = crop_resize(img, sq, image_size)
        images[v] = degrade(crop)
        boxes.append(sq)
        cams.append(cam)
    return (images, Rs) + ((np.stack(boxes), cams) if return_boxes else ())


def _pick(objs: Sequence[ObjectSpec], rng: np.random.Generator, mesh_fraction: float):
    proc = [o for o in objs if o.source == "procedural"]
    mesh = [o for o in objs if o.source != "procedural"]
    if mesh and (not proc or rng.random() < mesh_fraction):
        return mesh[int(rng.integers(len(mesh)))]
    return proc[int(rng.integers(len(proc)))]


def _split_code(split: str) -> int:
    return sum(ord(ch) * 31**i for i, ch in enumerate(split)) % (2**31)


def render_shard(
    path: Path, k: int, objects: Sequence[ObjectSpec], n: int, split: str, views_per_seq: int,
    image_size: int, seed: int, mode_mix: float, mesh_fraction: float, realism: float,
    on_sequence=None,
) -> Path:
    """Render shard `k` (n sequences) from an rng seeded by (seed, split, k) and write it."""
    from relpose_cli.io import atomic_path

    rng = np.random.default_rng([seed, _split_code(split), k])
    imgs = np.empty((n, views_per_seq, image_size, image_size, 3), np.uint8)
    rots = np.empty((n, views_per_seq, 3, 3), np.float32)
    names, cats, syms = [], [], []
    for i in range(n):
        obj = _pick(objects, rng, mesh_fraction)
        mode = "sphere" if rng.random() < mode_mix else "band"
        try:
            out = render_views(obj, views_per_seq, rng, image_size, mode, realism)
        except Exception as e:  # noqa: BLE001 - one broken mesh must not stop the cache
            logger.warning("render of %s failed (%s); using a procedural box", obj.name, e)
            obj = procedural_spec("box", int(rng.integers(1 << 30)))
            out = render_views(obj, views_per_seq, rng, image_size, mode, realism)
        imgs[i], R = out
        rots[i] = R
        names.append(obj.name)
        cats.append(obj.category)
        syms.append(obj.symmetry)
        if on_sequence is not None:
            on_sequence()
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, images=imgs, rotations=rots, names=np.array(names),
                                categories=np.array(cats), symmetry=np.array(syms))
    return path


def build_cache(
    out_dir: str | Path,
    split: str = "train",
    n_sequences: int = 2000,
    views_per_seq: int = 8,
    image_size: int = 160,
    seed: int = 0,
    mode_mix: float = 0.3,
    shard_size: int = 64,
    mesh_fraction: float = 0.5,
    realism: float = 1.0,
    quiet: bool = False,
    objects: Sequence[ObjectSpec] | None = None,
    shards: Sequence[int] | None = None,
    split_seed: int = 0,
) -> list[Path]:
    """Render `n_sequences` sequences of `split` objects into `.npz` shards in `out_dir`.

    Shard k (`shard_00000.npz`...) holds images (B, V, S, S, 3) uint8, rotations (B, V, 3, 3)
    float32 (R_cam_from_world), names, categories, symmetry (B,) str. It is rendered from an rng
    seeded by (seed, split, k), so the cache is reproducible and finished shards are skipped on
    a rerun (resumable). `mode_mix` is the fraction of sequences with whole-sphere cameras (the
    rest use the band); `mesh_fraction` the share of real-mesh objects when meshes are present.
    `shards` restricts the work to those shard indices (parallel workers); `objects` overrides
    the split's object list, which is otherwise `list_objects(split_seed)[split]`. Returns all
    shard paths.
    """
    from relpose_cli.io import write_text_atomic
    from relpose_cli.progress import progress

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if objects is None:
        splits = list_objects(seed=split_seed)
        if split not in splits:
            raise RelposeError(f"unknown split {split!r}; use one of {', '.join(splits)}")
        objects = splits[split]
    if not objects:
        raise RelposeError(f"split {split!r} has no objects")
    n_shards = math.ceil(n_sequences / shard_size)
    paths = [out / f"shard_{k:05d}.npz" for k in range(n_shards)]
    meta = dict(format=SHARD_FORMAT, split=split, sequences=n_sequences, views=views_per_seq,
                image_size=image_size, seed=seed, mode_mix=mode_mix, shard_size=shard_size,
                mesh_fraction=mesh_fraction, realism=realism, split_seed=split_seed)
    write_text_atomic(out / "meta.json", json.dumps(meta, indent=1) + "\n")
    todo = range(n_shards) if shards is None else shards
    t0, done = time.time(), 0
    with progress(quiet) as bar:
        total = sum(min(shard_size, n_sequences - k * shard_size) for k in todo)
        task = bar.add_task(f"render {split}", total=total)
        for k in todo:
            b = min(shard_size, n_sequences - k * shard_size)
            if paths[k].exists():
                bar.advance(task, b)
                continue
            render_shard(paths[k], k, objects, b, split, views_per_seq, image_size, seed,
                         mode_mix, mesh_fraction, realism, lambda: bar.advance(task, 1))
            done += b
    if done:
        dt = time.time() - t0
        logger.info("rendered %d sequences in %.1fs (%.2f seq/s)", done, dt, done / dt)
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    """Shell entry: render a cache of training sequences."""
    import logging

    ap = argparse.ArgumentParser(prog="python -m relpose_cli.synthetic.sequences",
                                 description="Render multi-view training sequences into shards.")
    ap.add_argument("--out", required=True, help="output folder for shard_*.npz")
    ap.add_argument("--split", default="train", help="train | val | test | test_categories")
    ap.add_argument("--sequences", type=int, default=2000)
    ap.add_argument("--views", type=int, default=8, help="views per sequence")
    ap.add_argument("--size", type=int, default=160, help="crop size S")
    ap.add_argument("--seed", type=int, default=0, help="render seed")
    ap.add_argument("--split-seed", type=int, default=0, help="seed of the object split")
    ap.add_argument("--sphere", type=float, default=0.3, help="fraction of whole-sphere sequences")
    ap.add_argument("--mesh-fraction", type=float, default=0.5, help="share of real meshes")
    ap.add_argument("--shard-size", type=int, default=64)
    ap.add_argument("--realism", type=float, default=1.0, help="degradation strength (0 = off)")
    ap.add_argument("--workers", type=int, default=1, help="processes (each renders shards)")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    kw = dict(split=a.split, n_sequences=a.sequences, views_per_seq=a.views,
              image_size=a.size, seed=a.seed, mode_mix=a.sphere, shard_size=a.shard_size,
              mesh_fraction=a.mesh_fraction, realism=a.realism, split_seed=a.split_seed)
    try:
        if a.workers > 1:
            _parallel(a.out, a.workers, kw)
        else:
            build_cache(a.out, quiet=a.quiet, **kw)
    except RelposeError as e:
        logger.error("error: %s", e)
        return 2
    return 0


def _shard_job(args: tuple) -> None:
    out, kw, shards = args
    build_cache(out, quiet=True, shards=shards, **kw)


def _parallel(out: str, workers: int, kw: dict) -> None:
    """Render shards in `workers` spawned processes (one GL context each), then verify."""
    import multiprocessing as mp

    n_shards = math.ceil(kw["n_sequences"] / kw["shard_size"])
    jobs = [(out, kw, list(range(w, n_shards, workers))) for w in range(workers)]
    with mp.get_context("spawn").Pool(workers) as pool:
        pool.map(_shard_job, jobs)
    build_cache(out, quiet=True, **kw)  # renders anything a worker left undone


if __name__ == "__main__":
    raise SystemExit(main())
