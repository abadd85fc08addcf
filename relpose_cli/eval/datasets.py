"""Datasets other than CO3D, adapted to `SequenceDataset`: posed photo folders and renders.

`FolderDataset`: photo sets with `cameras_gt.json`. `synthetic_dataset`: held-out rendered
objects with exact cameras, kept in memory (`InMemoryDataset`).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from relpose_cli.data.co3d import Sequence
from relpose_cli.data.sampling import sequence_seed
from relpose_cli.errors import RelposeError
from relpose_cli.log import logger


class FolderDataset:
    """Photo sets with `cameras_gt.json` (DESIGN.md): DIR itself, or every sub-folder that has one.

    Each photo set is one sequence; its category is the folder name (group 'other' unless it is a
    CO3D category name). Boxes come from bboxes.json / masks/ like `relpose solve`; without
    either, `box` = "auto" estimates them (rows of NaN in seq.boxes: the whole image) or "whole".
    """

    name = "folder"

    def __init__(self, root: str | Path, box: str = "whole") -> None:
        from relpose_cli.data.folder import GT_FILE, load_photo_set

        root = Path(root)
        if not root.is_dir():
            raise RelposeError(f"folder not found: {root}")
        dirs = [root] if (root / GT_FILE).is_file() else sorted(
            p for p in root.iterdir() if (p / GT_FILE).is_file()
        )
        if not dirs:
            raise RelposeError(f"no {GT_FILE} in {root} or its sub-folders")
        self._seqs: list[Sequence] = []
        for d in dirs:
            ps = load_photo_set(d, box=box)
            gt = ps.gt or {}
            keep = [k for k, n in enumerate(ps.names) if n in gt]
            if len(keep) < 2:
                raise RelposeError(f"{d / GT_FILE}: fewer than 2 images have a camera")
            cams = [gt[ps.names[k]] for k in keep]
            self._seqs.append(
                Sequence(
                    name=d.name,
                    category=d.name,
                    image_paths=[ps.paths[k] for k in keep],
                    R=np.stack([c.R for c in cams]),
                    t=np.stack([c.t for c in cams]),
                    K=np.stack([c.K for c in cams]),
                    sizes=np.array([ps.sizes[k] for k in keep], dtype=np.int64),
                    boxes=None if ps.boxes is None else np.array(
                        [ps.boxes[k] or (np.nan,) * 4 for k in keep], dtype=np.float64),
                )
            )

    def sequences(self) -> list[Sequence]:
        return list(self._seqs)

    def load_crops(self, seq: Sequence, indices: Any, size: int) -> np.ndarray:
        from relpose_cli.data.co3d import crop_frame

        return np.stack([crop_frame(seq, int(i), size) for i in indices])


class InMemoryDataset:
    """Sequences whose frames are already images in memory (e.g. synthetic renders).

    images[name]: (V, S0, S0, 3) uint8 object-centred renders; crops are these, resized.
    """

    def __init__(self, name: str, seqs: list[Sequence], images: dict[str, np.ndarray]) -> None:
        self.name, self._seqs, self._images = name, seqs, images

    def sequences(self) -> list[Sequence]:
        return list(self._seqs)

    def load_frames(self, seq: Sequence, indices: Any) -> tuple[list[np.ndarray], None]:
        """The stored renders as full frames (no box: the whole render); only crops are kept,
        so a frame is its crop."""
        imgs = self._images[f"{seq.category}/{seq.name}"][list(indices)]
        return list(imgs), None

    def load_crops(self, seq: Sequence, indices: Any, size: int) -> np.ndarray:
        from PIL import Image

        imgs = self._images[f"{seq.category}/{seq.name}"][list(indices)]
        if imgs.shape[1] == size:
            return imgs
        return np.stack([
            np.asarray(Image.fromarray(im).resize((size, size), Image.Resampling.BICUBIC))
            for im in imgs
        ])


def _round_robin(specs: list[Any], count: int) -> list[Any]:
    """Up to `count` specs taken one category at a time (instance 0 of each, then 1, ...)."""
    by_cat: dict[str, list[Any]] = defaultdict(list)
    for sp in specs:
        by_cat[sp.category].append(sp)
    out: list[Any] = []
    depth = 0
    while len(out) < count and any(depth < len(v) for v in by_cat.values()):
        for cat in sorted(by_cat):
            if depth < len(by_cat[cat]) and len(out) < count:
                out.append(by_cat[cat][depth])
        depth += 1
    return out


def synthetic_dataset(
    n_objects: int = 8, n_views: int = 20, image_size: int = 224, seed: int = 0,
    categories: list[str] | None = None,
) -> InMemoryDataset:
    """Held-out rendered objects with exact cameras, generated reproducibly.

    Objects come from relpose_cli.synthetic.objects.list_objects(): `n_objects` held-out instances
    of training categories (group "seen") and `n_objects` objects of held-out categories (group
    "unseen"), taken round-robin over categories; `categories` filters by category name. Each
    object gets `n_views` turntable-band views rendered with a generator seeded from `seed` and
    the object's name, so every run (and shard) sees the same images.
    """
    from relpose_cli.synthetic.backgrounds import PHOTO_DIRS, photo_background_count
    from relpose_cli.synthetic.crops import crop_intrinsics
    from relpose_cli.synthetic.objects import list_objects
    from relpose_cli.synthetic.sequences import render_views

    if not photo_background_count():
        logger.warning("no background photos in %s: the renders use plain, gradient and noise "
                       "backgrounds only, so scores differ from runs on a machine that has them",
                       " or ".join(PHOTO_DIRS))
    splits = list_objects()
    chosen: list[tuple[str, Any]] = []
    for key, group in (("test", "seen"), ("test_categories", "unseen")):
        specs = [sp for sp in splits[key] if not categories or sp.category in categories]
        chosen += [(group, sp) for sp in _round_robin(specs, n_objects)]
    if not chosen:
        known = sorted({sp.category for v in splits.values() for sp in v})
        raise RelposeError(
            f"no synthetic test objects in categories {', '.join(categories or [])} "
            f"(available: {', '.join(known)})"
        )
    seqs, images = [], {}
    for group, spec in chosen:
        rng = np.random.default_rng(sequence_seed(seed, "synthetic", spec.name))
        imgs, R, boxes, cams = render_views(
            spec, n_views, rng, image_size=image_size, mode="band", return_boxes=True
        )
        name = spec.name.replace("/", "_")
        images[f"{spec.category}/{name}"] = np.asarray(imgs)
        v = len(R)
        seqs.append(Sequence(
            name=name, category=spec.category, group=group,
            image_paths=[Path(f"{spec.category}/{name}/{i:03d}.png") for i in range(v)],
            R=np.asarray(R, dtype=np.float64), t=np.tile([0.0, 0.0, 1.0], (v, 1)),
            K=np.stack([crop_intrinsics(c.K, b, image_size)
                        for c, b in zip(cams, boxes, strict=True)]),
            sizes=np.full((v, 2), image_size, dtype=np.int64),
        ))
    return InMemoryDataset("synthetic", seqs, images)
