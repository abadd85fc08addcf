"""Bench: hybrid v2 (`relpose solve`'s default geometry) against COLMAP and the learned model.

For each N and draw of a posed photo set (uniform frames, then seeded random draws), on a
temporary folder of symlinks (with the set's masks/ or bboxes.json when it has them):
- COLMAP incremental / COLMAP global: the plain pycolmap pipeline (`eval/colmap_baseline.py`:
  whole images, one camera per image, SIFT, exhaustive matching, the incremental or the global
  mapper); images it does not register get the identity (the paper's rule);
- geometry only: our reconstruction (`inference/colmap_engine.py`: one shared camera, features
  where `folder.keypoint_region` says, global mapper), identity for the rest (`--geometry only`);
- learned alone: `estimate_rotations` (`--geometry off`);
- hybrid v2: our reconstruction's cameras kept where it registered at least MIN_REGISTERED
  images, the learned energies placing the rest (`--geometry auto`, the default).
Acc@15 / Acc@30 over all ordered pairs against cameras_gt.json, the registered shares and the
seconds. With --reference colmap (sets without cameras, e.g. the CO3D frames), the reference is
the plain incremental COLMAP pipeline on all frames of the set, and only the frames it registers
are sampled (nothing is scored when it registers fewer than 3).

    python bench/hybrid_v2.py ../shared/photos/posed/gold_cape --ns 3,5,10,20 --draws 3
    python bench/hybrid_v2.py ../shared/photos/co3d_subset/*/* --reference colmap --ns 3,5,10
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from autobox_solve import _link_set  # noqa: E402  (symlinked subsets of a posed set)

from relpose_cli.data.folder import (  # noqa: E402
    keypoint_region,
    load_crops,
    load_photo_set,
)
from relpose_cli.data.images import to_tensor  # noqa: E402
from relpose_cli.data.sampling import draws  # noqa: E402
from relpose_cli.eval.colmap_baseline import run_colmap, run_colmap_mappers  # noqa: E402
from relpose_cli.inference.colmap_engine import reconstruct  # noqa: E402
from relpose_cli.inference.pipeline import (  # noqa: E402
    colmap_hybrid_rotations,
    colmap_only_rotations,
    estimate_rotations,
    pairwise_accuracy,
)
from relpose_cli.model.weights import load_model  # noqa: E402

METHODS = ("COLMAP incremental", "COLMAP global", "geometry only", "learned alone", "hybrid v2")
PLAIN = {"COLMAP incremental": "incremental", "COLMAP global": "global"}
CONVENTION = "opencv world-to-camera: x_cam = R @ X_world + t"


def _linked(paths: list[Path], images: Path) -> list[str]:
    """Symlink `paths` into `images` as 000.jpg, 001.png, ... -> those names."""
    images.mkdir()
    names = [f"{k:03d}{p.suffix.lower()}" for k, p in enumerate(paths)]
    for name, p in zip(names, paths, strict=True):
        (images / name).symlink_to(p.resolve())
    return names


def plain_colmap(paths: list[Path], seed: int = 0) -> dict[str, tuple[np.ndarray, float]]:
    """{mapper: (rotations (identity where unregistered), registered share)} of the plain
    pipeline, both mappers on one extraction and matching."""
    with tempfile.TemporaryDirectory(prefix="relpose-plain-") as tmp:
        images = Path(tmp) / "images"
        names = _linked(paths, images)
        regs = run_colmap_mappers(images, Path(tmp), names, seed, tuple(PLAIN.values()))
    out = {}
    for mapper, reg in regs.items():
        R = np.tile(np.eye(3), (len(paths), 1, 1))
        for k, name in enumerate(names):
            if name in reg:
                R[k] = reg[name]
        out[mapper] = (R, sum(n in reg for n in names) / len(names))
    return out


def subset_photo_set(src, idx, folder: Path):
    """The photos `idx` of `src` linked into `folder` (with their masks, bboxes.json and
    cameras_gt.json), loaded as `relpose solve` loads a folder."""
    _link_set(src, idx, folder, with_masks=(src.root / "masks").is_dir())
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


def geometry_scores(rotations: dict[int, np.ndarray], R_gt: np.ndarray
                    ) -> tuple[float, float | None]:
    """Acc@30 of a reconstruction's {index: R} over all ordered pairs (identity where
    unregistered, the paper's rule) and over the pairs of registered images (None below 2)."""
    R = np.tile(np.eye(3), (len(R_gt), 1, 1))
    for k, r in rotations.items():
        R[k] = r
    keys = sorted(rotations)
    among = (pairwise_accuracy(np.stack([rotations[k] for k in keys]), R_gt[keys])[30.0]
             if len(keys) >= 2 else None)
    return pairwise_accuracy(R, R_gt)[30.0], among


def run_draw(src, idx, model) -> dict:
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="relpose-hybrid-v2-") as tmp:
        ps = subset_photo_set(src, idx, Path(tmp) / "set")
        crops = load_crops(ps, model.image_size)
        images = to_tensor([c.image for c in crops])
        R_gt = np.stack([ps.gt[n].R for n in ps.names])
        t = time.perf_counter()
        plain = plain_colmap(ps.paths)
        out["s plain"] = time.perf_counter() - t
        for name, mapper in PLAIN.items():
            R, share = plain[mapper]
            out[name], out[f"reg {name}"] = pairwise_accuracy(R, R_gt), share
        t0 = time.perf_counter()
        boxes, masks = keypoint_region(ps)  # as `relpose solve` (no EXIF focal here)
        recon = reconstruct(ps.paths, ps.sizes, boxes, ps.orientations, masks=masks)
        t1 = time.perf_counter()
        with torch.no_grad():
            learned = estimate_rotations(model, images).rotations.numpy()
            t2 = time.perf_counter()
            checked = colmap_hybrid_rotations(model, images, recon)
            hybrid = checked.rotations.numpy()
            t3 = time.perf_counter()
    only = colmap_only_rotations(recon, len(idx)).rotations.numpy()
    out.update({"geometry only": pairwise_accuracy(only, R_gt),
                "learned alone": pairwise_accuracy(learned, R_gt),
                "hybrid v2": pairwise_accuracy(hybrid, R_gt),
                "reg geometry only": len(recon.rotations) / len(idx), "focal": recon.focal,
                "contradicted": checked.settings.get("colmap_contradicted", []),
                "colmap used": checked.settings.get("colmap_used"),
                "view-graph focal": recon.calibrated_focal,
                "s geometry only": t1 - t0, "s learned": t2 - t1, "s hybrid": t3 - t2})
    return out


def colmap_reference(folder: Path, dst: Path) -> Path | None:
    """dst: the frames of `folder` that plain incremental COLMAP registers from all frames, with
    their masks and a cameras_gt.json of COLMAP's rotations; None when it registers < 3."""
    ps = load_photo_set(folder, box="whole")
    with tempfile.TemporaryDirectory(prefix="relpose-ref-") as tmp:
        images = Path(tmp) / "images"
        names = _linked(ps.paths, images)
        reg = run_colmap(images, Path(tmp), names)
    keep = [k for k, name in enumerate(names) if name in reg]
    print(f"{folder}: reference COLMAP registers {len(keep)} of {len(names)} frames")
    if len(keep) < 3:
        return None
    (dst / "images").mkdir(parents=True)
    frames = []
    for k in keep:
        p = ps.paths[k]
        (dst / "images" / p.name).symlink_to(p.resolve())
        mask = folder / "masks" / f"{p.stem}.png"
        if mask.is_file():
            (dst / "masks").mkdir(exist_ok=True)
            (dst / "masks" / mask.name).symlink_to(mask.resolve())
        w, h = ps.sizes[k]
        K = [[float(max(w, h)), 0.0, w / 2], [0.0, float(max(w, h)), h / 2], [0.0, 0.0, 1.0]]
        frames.append({"file": f"images/{p.name}", "width": w, "height": h, "K": K,
                       "R": reg[names[k]].tolist(), "t": [0.0, 0.0, 1.0]})
    (dst / "cameras_gt.json").write_text(json.dumps({"convention": CONVENTION, "frames": frames}))
    return dst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    cell_arguments(ap, "3,5,10,20", 3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", type=Path, nargs="+",
                    help="reprint the tables from --jsonl files instead of running")
    args = ap.parse_args()
    if args.report:
        report(args.report)
        return
    torch.set_num_threads(2)
    model = load_model(None)
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores\n")
    print("| set | N | draw | " + " | ".join(f"{m} Acc@15 / 30" for m in METHODS)
          + " | registered inc / glob / ours | focal | s plain COLMAP / ours / learned / hybrid |")
    print("|---|---|---|" + "---|" * (len(METHODS) + 3))
    rows = []
    for label_set, n, label, src, idx in cells(args.folders, args.ns, args.draws, args.seed,
                                               args.reference):
        r = run_draw(src, idx, model)
        rows.append((label_set, n, r))
        if args.jsonl:
            with args.jsonl.open("a") as fh:
                fh.write(json.dumps({"set": label_set, "n": n, "draw": label, **{
                    k: ({str(t): a for t, a in v.items()} if isinstance(v, dict)
                        else v) for k, v in r.items()}}) + "\n")
        focal = f"{r['focal']:.0f}" if r["focal"] else "–"
        print(f"| {label_set} | {n} | {label} | " + " | ".join(
            f"{100 * r[m][15.0]:.1f} / {100 * r[m][30.0]:.1f}" for m in METHODS)
            + f" | {r['reg COLMAP incremental']:.2f} / {r['reg COLMAP global']:.2f}"
            f" / {r['reg geometry only']:.2f} | {focal} | "
            f"{r['s plain']:.1f} / "
            f"{r['s geometry only']:.1f} / {r['s learned']:.1f} / "
            f"{r['s hybrid']:.1f} |", flush=True)
    summarise(rows)


def report(files: list[Path]) -> None:
    """The per-draw and summary tables from --jsonl rows (Acc@15 / Acc@30 %)."""
    rows = []
    print("| set | N | draw | " + " | ".join(METHODS) + " | registered inc / glob / ours |")
    print("|---|---|---|" + "---|" * (len(METHODS) + 1))
    for path in files:
        for line in path.read_text().splitlines():
            d = json.loads(line)
            r = {k: ({float(t): a for t, a in v.items()} if isinstance(v, dict) else v)
                 for k, v in d.items()}
            rows.append((d["set"], d["n"], r))
            print(f"| {d['set']} | {d['n']} | {d['draw']} | " + " | ".join(
                f"{100 * r[m][15.0]:.1f} / {100 * r[m][30.0]:.1f}" for m in METHODS)
                + f" | {r['reg COLMAP incremental']:.2f} / {r['reg COLMAP global']:.2f} / "
                f"{r['reg geometry only']:.2f} |")
    summarise(rows)


def summarise(rows: list[tuple[str, int, dict]]) -> None:
    """Mean Acc@30 per set and N, and the two acceptance checks cell by cell."""
    print("\nmean Acc@30 (%) over draws:\n")
    print("| set | N | draws | " + " | ".join(METHODS) + " |")
    print("|---|---|---|" + "---|" * len(METHODS))
    for key in sorted({(s, n) for s, n, _ in rows}):
        sel = [r for s, n, r in rows if (s, n) == key]
        print(f"| {key[0]} | {key[1]} | {len(sel)} | " + " | ".join(
            f"{np.mean([100 * r[m][30.0] for r in sel]):.1f}" for m in METHODS) + " |")
    vs_learned = [100 * (r["hybrid v2"][30.0] - r["learned alone"][30.0]) for _, _, r in rows]
    dense = []  # cells where a plain COLMAP registers >= 80 %: hybrid − that COLMAP
    for _, _, r in rows:
        for m in PLAIN:
            if r[f"reg {m}"] >= 0.8:
                dense.append(100 * (r["hybrid v2"][30.0] - r[m][30.0]))
    print(f"\nhybrid v2 − learned alone, Acc@30 points over {len(vs_learned)} cells: "
          f"min {min(vs_learned):+.1f}, cells below −2: {sum(v < -2 for v in vs_learned)}")
    if dense:
        print(f"hybrid v2 − COLMAP where it registers ≥ 80 % ({len(dense)} cell-mappers): "
              f"min {min(dense):+.1f}, below −2: {sum(v < -2 for v in dense)}")
    else:
        print("no cell where plain COLMAP registers ≥ 80 % of the images")


if __name__ == "__main__":
    main()
