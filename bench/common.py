"""Helpers the benches share: photo subsets linked into temporary folders, the cells (set, N,
draw) a bench runs over, and COLMAP's own registrations as a reference."""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from relpose_cli.data.folder import GT_FILE, load_photo_set
from relpose_cli.data.sampling import draws
from relpose_cli.eval.colmap_baseline import run_colmap

CONVENTION = "opencv world-to-camera: x_cam = R @ X_world + t"


def machine_load() -> str:
    """The line every bench prints first: the machine's load, since timings depend on it."""
    return f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores"


def by_baseline(errors: list[float], baselines: list[float]) -> dict:
    """Accuracy of the same pairs grouped by their true relative rotation angle (degrees)."""
    import torch

    from relpose_cli.eval.metrics import accuracy, baseline_bands

    e, b = torch.tensor(errors), torch.tensor(baselines)
    rows = {}
    for label, sel in baseline_bands(b):
        if sel.any():
            rows[f"baseline {label} ({int(sel.sum())} pairs)"] = {
                "acc15": accuracy(e[sel].numpy(), 15.0),
                "acc30": accuracy(e[sel].numpy(), 30.0),
                "median_err": float(e[sel].median()),
            }
    return rows


def solve_and_score(folder: Path, gt: dict, options: list[str], label: str
                    ) -> dict[float, float]:
    """`relpose solve folder -q` with `options` (in-process), its cams.json scored against the
    ground truth `gt` (name -> camera): {15.0: Acc@15, 30.0: Acc@30} over all ordered pairs."""
    from typer.testing import CliRunner

    from relpose_cli.cli.app import app
    from relpose_cli.inference.pipeline import pairwise_accuracy

    out = folder / "cams.json"
    res = CliRunner().invoke(app, ["solve", str(folder), "--out", str(out), "-q", *options])
    if res.exit_code != 0:
        raise SystemExit(f"solve failed on {label}: {res.output}")
    images = json.loads(out.read_text())["images"]
    R = np.array([im["R_cam_from_world"] for im in images])
    return pairwise_accuracy(R, np.stack([gt[im["name"]].R for im in images]))


def link_set(src, indices: np.ndarray, dst: Path, with_masks: bool) -> None:
    """dst/images/<chosen photos> (+ dst/masks/<their masks>) and cameras_gt.json, as symlinks."""
    (dst / "images").mkdir(parents=True)
    for k in indices:
        p = src.paths[int(k)]
        (dst / "images" / p.name).symlink_to(p.resolve())
        if with_masks:
            (dst / "masks").mkdir(exist_ok=True)
            mask = src.root / "masks" / (p.stem + ".png")
            (dst / "masks" / mask.name).symlink_to(mask.resolve())
    (dst / GT_FILE).symlink_to((src.root / GT_FILE).resolve())


def linked(paths: list[Path], images: Path) -> list[str]:
    """Symlink `paths` into `images` as 000.jpg, 001.png, ... -> those names."""
    images.mkdir()
    names = [f"{k:03d}{p.suffix.lower()}" for k, p in enumerate(paths)]
    for name, p in zip(names, paths, strict=True):
        (images / name).symlink_to(p.resolve())
    return names


def subset_photo_set(src, idx, folder: Path):
    """The photos `idx` of `src` linked into `folder` (with their masks, bboxes.json and
    cameras_gt.json), loaded as `relpose solve` loads a folder."""
    link_set(src, idx, folder, with_masks=(src.root / "masks").is_dir())
    if (src.root / "bboxes.json").is_file():  # a mapping by name fits any subset
        (folder / "bboxes.json").symlink_to((src.root / "bboxes.json").resolve())
    return load_photo_set(folder, box="auto")


def cells(folders: list[Path], ns: str, n_draws: int, seed: int = 0, reference: str = "gt"):
    """(set label, N, draw label, photo set, frame indices) of every cell of the benches: each
    folder (or, with reference "colmap", the frames plain COLMAP registers from all of them,
    `colmap_reference`), each N of the comma-separated `ns` it has enough frames for, uniform
    then `n_draws` random draws."""
    with tempfile.TemporaryDirectory(prefix="relpose-refs-") as refs:
        for f_idx, folder in enumerate(folders):
            root = folder
            if reference == "colmap":
                root = colmap_reference(folder, Path(refs) / str(f_idx))
                if root is None:
                    continue
            src = load_photo_set(root)
            label_set = "/".join(folder.parts[-2:])
            for n in (int(v) for v in ns.split(",")):
                if n > len(src):
                    continue
                for label, idx in draws(len(src), n, n_draws, seed):
                    yield label_set, n, label, src, idx


def linked_cells(folders: list[Path], ns: str, n_draws: int, seed: int = 0,
                 reference: str = "gt"):
    """`cells`, each as (set label, N, draw label, photo set of its frames), the frames linked
    into a temporary folder that lasts while the caller works on that cell."""
    for label_set, n, label, src, idx in cells(folders, ns, n_draws, seed, reference):
        with tempfile.TemporaryDirectory(prefix="relpose-cell-") as tmp:
            yield label_set, n, label, subset_photo_set(src, idx, Path(tmp) / "set")


def cell_arguments(ap: argparse.ArgumentParser, ns: str, draws: int, folders: str = "+",
                   reference: bool = True) -> None:
    """The options of a bench over `linked_cells`: photo set folders, --ns, --draws and (with
    `reference`) --reference and --jsonl."""
    ap.add_argument("folders", type=Path, nargs=folders,
                    help="photo sets with images/ and cameras_gt.json"
                    + (" (or see --reference)" if reference else ""))
    ap.add_argument("--ns", default=ns, help="comma-separated N")
    ap.add_argument("--draws", type=int, default=draws, help="random draws besides uniform")
    if reference:
        ap.add_argument("--reference", choices=("gt", "colmap"), default="gt")
        ap.add_argument("--jsonl", type=Path, help="also append one JSON row per draw here")


def colmap_reference(folder: Path, dst: Path) -> Path | None:
    """dst: the frames of `folder` that plain incremental COLMAP registers from all frames, with
    their masks and a cameras_gt.json of COLMAP's rotations; None when it registers < 3."""
    ps = load_photo_set(folder, box="whole")
    with tempfile.TemporaryDirectory(prefix="relpose-ref-") as tmp:
        images = Path(tmp) / "images"
        names = linked(ps.paths, images)
        reg = run_colmap(images, Path(tmp), names)
    keep = [k for k, name in enumerate(names) if name in reg]
    print(f"{folder}: reference COLMAP registers {len(keep)} of {len(names)} frames")
    if len(keep) < 3:
        return None
    write_reference(ps, folder, {k: reg[names[k]] for k in keep}, dst)
    return dst


def write_reference(ps, folder: Path, rotations: dict[int, np.ndarray], dst: Path) -> None:
    """dst: the photos of `ps` (loaded from folder) with a rotation in `rotations` ({index:
    R_cam_from_world}), linked with their masks, and a cameras_gt.json of those rotations."""
    (dst / "images").mkdir(parents=True)
    frames = []
    for k, R in sorted(rotations.items()):
        p = ps.paths[k]
        (dst / "images" / p.name).symlink_to(p.resolve())
        mask = folder / "masks" / f"{p.stem}.png"
        if mask.is_file():
            (dst / "masks").mkdir(exist_ok=True)
            (dst / "masks" / mask.name).symlink_to(mask.resolve())
        w, h = ps.sizes[k]
        K = [[float(max(w, h)), 0.0, w / 2], [0.0, float(max(w, h)), h / 2], [0.0, 0.0, 1.0]]
        frames.append({"file": f"images/{p.name}", "width": w, "height": h, "K": K,
                       "R": np.asarray(R).tolist(), "t": [0.0, 0.0, 1.0]})
    (dst / GT_FILE).write_text(json.dumps({"convention": CONVENTION, "frames": frames}))
