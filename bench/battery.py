"""Bench: the battery. `relpose solve`'s default against COLMAP's defaults and the learned model,
on captures shot the ways people shoot them.

    python bench/battery.py render /tmp/battery            # the rendered captures (~3 min)
    python bench/battery.py run SET ... --jsonl rows.jsonl [--ns 3,5,10,20] [--draws 4]
    python bench/battery.py report rows.jsonl ...
    python bench/battery.py again SET N DRAW [--runs 6]   # does the reference repeat there?
    python bench/battery.py bands SET ... [--photos 16] [--per-band 10] [--sets-n 5,10]
    python bench/battery.py reach SET ... --rows rows.jsonl [--reach 45,60,90]

A SET is a folder (images/, cameras_gt.json, optional masks/), optionally `@PX` (a copy with
the long side at PX pixels, made once under --cache), `:nomask` (the masks left out) and
`:colmap` (no cameras of its own, e.g. a CO3D sequence: the reference cameras are COLMAP's on
all of its frames, the mapper registering more, incremental on a tie; only the frames it
registers are drawn). Per cell (set, N) the uniform frames and --draws random draws; per draw:

- `reference`: pycolmap 4.2's own pipeline, its defaults except SIFT on at most 1000 px
  (`eval.colmap_baseline.run_colmap_mappers`: a camera per image, exhaustive matching, default
  verification), the set's masks as given where the cell has them, then the incremental and
  the global mapper on the same database; unregistered photos get the identity (the paper's
  rule);
- `default`: `relpose solve`'s defaults (in process, `api.solve`); `kept` counts the cameras
  cams.json takes from the reconstruction (`source` "reconstruction");
- `learned`: the learned model alone (`--geometry off`), and on the same pairwise table the
  learned check's verdict on the default's weakly supported cameras (right: it contradicts a
  camera > 30 degrees off, or passes one that is not);
- `reference3`: `reference` RUNS (3) times, the rule for both references on real cells at
  N <= 20 (the global mapper varies from run to run): each mapper's entry is its median run by
  Acc@30, with that run's registrations, every run's numbers under "runs" (`median_runs`);
- `hloc`: the learned-matches reference, the same COLMAP pipeline with the learned front end
  instead of SIFT and nothing of relpose, what a user who assembles hloc would run: COLMAP's
  import (a default SIMPLE_RADIAL camera per image), XFeat + LighterGlue (HLOC_CONF: 2,048
  points, at most 1000 px) on every photo once and every pair once, matches kept inside the
  reference's binarized masks (`learned_geometry.learned_database`, the learned matches alone),
  then RUNS times COLMAP's verification (`pycolmap.verify_matches`, seeded as the reference)
  and both mappers on a fresh copy of that database, kept as reference3's; the row adds the
  front end's seconds a photo (`extract_s_photo`) and a pair (`match_s_pair`).

`bands` (issue 47) compares the front ends by band of the true relative angle on posed sets
(`pair_bands`): photo pairs drawn in each band (BANDS) among --photos evenly spaced photos;
SIFT (COLMAP's, at most 1000 px, the pairs from a pairs file) and each --frontends conf
(`learned_geometry.learned_database` on the same photos and pairs, without SIFT's matches),
each verified by COLMAP with the true intrinsics and `compute_relative_pose`; a pair with
fewer than MIN_INLIERS inliers or no rotation counts as wrong; Acc@15 / Acc@30, median
inliers, seconds a photo (extraction) and a pair (matching and verification). With --sets-n,
`set_variants`: N evenly spaced photos reconstructed (`colmap_engine.reconstruct`) by SIFT
alone, with the learned matches joined to SIFT's (the default, `learned_geometry.JOIN`), and
with a database of the learned matches alone on every pair.

`reach` (issue 47) estimates from the truth what geometry of a given reach could give on the
battery's cells: pairs joined by a chain of pairs closer than the reach counted right, the
others at the draw's learned rate (`reach`'s docstring).

Rows are appended to --jsonl one per (set, N, draw, method) and skipped when already there, so
a run can stop and go on. `report` prints the per-cell means with standard errors and checks the
acceptance rules of the hybrid v3 issue draw by draw; a draw's reference3 row stands for its
reference row; the hloc columns take per draw the better mapper among those registering at
least 80 % of the photos (0 where neither does, as the verdict's floor), and a second table
counts the cells by N where the default beats, ties (within 2 points) or loses to it; a line
gives the default's mean Acc@30 on the real cells (posed/, CO3D) at N = 3, 5, 10.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import linked, machine_load, write_reference  # noqa: E402

from relpose_cli.data.folder import GT_FILE, load_photo_set  # noqa: E402
from relpose_cli.data.sampling import draws  # noqa: E402

METHODS = ("reference", "default", "learned")  # run's default; also "reference3", "hloc"
REFERENCE_SIZE = 1000  # SIFT's cap of the reference pipeline, as in the issue
MAPPERS = ("incremental", "global")
# reference3 and hloc run the reference this many times a draw and keep each mapper's median
# run by Acc@30 (issue 47, real cells at N <= 20): the global mapper varies from run to run
RUNS = 3
HLOC_CONF = "xfeat+lighterglue"  # hloc's reference: the learned front end (2,048 points, 1000 px)
CO3D = ("backpack", "chair", "hydrant", "plant")  # with "posed/": the real sets' labels


# ---------------------------------------------------------------- sets


def parse_set(spec: str, cache: Path) -> tuple[str, Path, bool]:
    """SET -> (label, folder with images/ and cameras_gt.json, with masks)."""
    flags = spec.split(":")
    path, _, px = flags[0].partition("@")
    src = Path(path)
    if not (src / "images").is_dir():
        raise SystemExit(f"{src}: no images/ folder")
    colmap = "colmap" in flags[1:]
    label = "/".join(src.parts[-2:]) + (f"@{px}" if px else "") + (
        ":nomask" if "nomask" in flags[1:] else "")
    root = src
    if colmap:
        root = colmap_truth(src, cache / ("truth-" + "-".join(src.parts[-2:])))
    if px:
        root = scaled_copy(root, int(px), cache / ("-".join(src.parts[-2:]) + f"@{px}"))
    masks = "nomask" not in flags[1:] and (root / "masks").is_dir()
    return label, root, masks


def scaled_copy(src: Path, px: int, dst: Path) -> Path:
    """dst: src's photos and masks with the long side at px pixels, cameras_gt.json's K scaled."""
    if (dst / GT_FILE).is_file():
        return dst
    tmp = dst.with_name(dst.name + ".part")
    shutil.rmtree(tmp, ignore_errors=True)
    gt = json.loads((src / GT_FILE).read_text())
    for sub, resample in (("images", Image.Resampling.LANCZOS),
                          ("masks", Image.Resampling.NEAREST)):
        if not (src / sub).is_dir():
            continue
        (tmp / sub).mkdir(parents=True)
        for p in sorted((src / sub).iterdir()):
            im = Image.open(p)
            s = px / max(im.size)
            im.resize((round(im.width * s), round(im.height * s)), resample).save(
                tmp / sub / (p.stem + (".png" if sub == "masks" else ".jpg")), quality=95)
    for fr in gt["frames"]:
        s = px / max(fr["width"], fr["height"])
        fr["file"] = "images/" + Path(fr["file"]).stem + ".jpg"
        fr["width"], fr["height"] = round(fr["width"] * s), round(fr["height"] * s)
        fr["K"] = (np.diag([s, s, 1.0]) @ np.asarray(fr["K"])).tolist()
    (tmp / GT_FILE).write_text(json.dumps(gt))
    tmp.rename(dst)
    return dst


def colmap_truth(src: Path, dst: Path) -> Path:
    """dst: the frames of src that the reference pipeline registers from all of them (both
    mappers; the one registering more, incremental on a tie), with masks and a cameras_gt.json
    of its rotations."""
    from relpose_cli.eval.colmap_baseline import run_colmap_mappers

    if (dst / GT_FILE).is_file():
        return dst
    ps = load_photo_set(src, box="whole")
    with tempfile.TemporaryDirectory(prefix="relpose-truth-") as tmp:
        names = linked(ps.paths, Path(tmp) / "images")
        regs = run_colmap_mappers(Path(tmp) / "images", Path(tmp), names, 0,
                                  max_image_size=REFERENCE_SIZE)
    mapper = max(("incremental", "global"), key=lambda m: (len(regs[m]), m == "incremental"))
    reg = regs[mapper]
    tmp_dst = dst.with_name(dst.name + ".part")
    shutil.rmtree(tmp_dst, ignore_errors=True)
    write_reference(ps, src, {k: reg[n] for k, n in enumerate(names) if n in reg}, tmp_dst)
    tmp_dst.rename(dst)
    print(f"{src}: the reference ({mapper}) registers {len(reg)} of {len(names)} frames")
    return dst


def link_draw(root: Path, names: list[str], masks: bool, dst: Path) -> None:
    """dst/images (+ masks/) and cameras_gt.json of the photos `names` of root, as symlinks."""
    (dst / "images").mkdir(parents=True)
    for name in names:
        (dst / "images" / name).symlink_to((root / "images" / name).resolve())
        mask = root / "masks" / (Path(name).stem + ".png")
        if masks and mask.is_file():
            (dst / "masks").mkdir(exist_ok=True)
            (dst / "masks" / mask.name).symlink_to(mask.resolve())
    (dst / GT_FILE).symlink_to((root / GT_FILE).resolve())


# ---------------------------------------------------------------- methods


def scores(R: np.ndarray, R_gt: np.ndarray) -> dict[str, float]:
    from relpose_cli.inference.pipeline import pairwise_accuracy

    acc = pairwise_accuracy(R, R_gt)
    return {"acc15": acc[15.0], "acc30": acc[30.0]}


def binary_masks(folder: Path, masks: bool, names: list[str], dst: Path) -> Path | None:
    """dst: the draw's masks as COLMAP mask files (<image name>.png), binarized at half scale
    as the reference passes them; None where the cell has no masks."""
    if not (masks and (folder / "masks").is_dir()):
        return None
    dst.mkdir()
    for name in names:
        m = Image.open(folder / "masks" / (Path(name).stem + ".png")).convert("L")
        m.point(lambda v: 255 if v > 127 else 0).save(dst / f"{name}.png")
    return dst


def mapper_scores(regs: dict[str, dict[str, np.ndarray]], names: list[str],
                  R_gt: np.ndarray) -> dict:
    """{mapper: {"registered", "acc15", "acc30"}}, unregistered photos at the identity."""
    out = {}
    for mapper, reg in regs.items():
        R = np.stack([reg.get(n, np.eye(3)) for n in names])
        out[mapper] = {"registered": len(reg), **scores(R, R_gt)}
    return out


def run_reference(folder: Path, masks: bool, R_gt: np.ndarray, names: list[str]) -> dict:
    from relpose_cli.eval.colmap_baseline import run_colmap_mappers

    t = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="relpose-ref-") as tmp:
        mask_dir = binary_masks(folder, masks, names, Path(tmp) / "masks")
        regs = run_colmap_mappers(folder / "images", Path(tmp), names, 0,
                                  max_image_size=REFERENCE_SIZE, mask_dir=mask_dir)
    return {"seconds": time.perf_counter() - t, **mapper_scores(regs, names, R_gt)}


def median_runs(runs: list[dict], seconds: float) -> dict:
    """A row of several runs of a reference: each mapper's entry is its median run by Acc@30
    (the middle one of an odd count, the lower middle of an even one; ties in run order), with
    that run's registrations; every run's numbers under "runs"."""
    row: dict = {"seconds": seconds}
    for mapper in MAPPERS:
        ranked = sorted(runs, key=lambda r: r[mapper]["acc30"])
        row[mapper] = ranked[(len(ranked) - 1) // 2][mapper]
    row["runs"] = runs
    return row


def run_reference3(folder: Path, masks: bool, R_gt: np.ndarray, names: list[str]) -> dict:
    """The SIFT reference RUNS times: `median_runs`."""
    t = time.perf_counter()
    runs = [run_reference(folder, masks, R_gt, names) for _ in range(RUNS)]
    return median_runs(runs, time.perf_counter() - t)


def run_hloc(folder: Path, masks: bool, R_gt: np.ndarray, names: list[str]) -> dict:
    """The learned-matches reference: the reference pipeline with HLOC_CONF's features (once
    a photo) and matches (every pair, once) instead of SIFT's, keypoints matched only inside
    the binarized masks, then RUNS times COLMAP's verification and both mappers on a fresh copy
    of the matched database (`median_runs`), plus the front end's seconds a photo and a pair."""
    import pycolmap

    from relpose_cli.eval.colmap_baseline import map_database, verification_options
    from relpose_cli.inference.learned_geometry import learned_database

    t = time.perf_counter()
    images = folder / "images"
    pairs = [(a, b) for a in range(len(names)) for b in range(a + 1, len(names))]
    with tempfile.TemporaryDirectory(prefix="relpose-hloc-") as tmp:
        tmp_path = Path(tmp)
        mask_dir = binary_masks(folder, masks, names, tmp_path / "masks")
        cameras = tmp_path / "cameras.db"  # COLMAP's import: a default camera per image
        pycolmap.Database.open(cameras).close()
        pycolmap.import_images(cameras, images, camera_mode=pycolmap.CameraMode.PER_IMAGE,
                               image_names=list(names))
        matched = tmp_path / "matched.db"
        stats = learned_database(pycolmap, HLOC_CONF, cameras, matched, images, mask_dir, names,
                                 [], 0, join=False, pairs=pairs, verify=False)
        if stats is None:
            raise RuntimeError(f"the front end {HLOC_CONF} failed (the warning above)")
        runs = []
        for k in range(RUNS):
            t_run = time.perf_counter()
            work = tmp_path / f"run{k}"
            work.mkdir()
            shutil.copyfile(matched, work / "database.db")
            pycolmap.verify_matches(work / "database.db", matched.with_suffix(".pairs.txt"),
                                    verification_options(0))
            regs = map_database(work / "database.db", images, work)
            runs.append({"seconds": time.perf_counter() - t_run,
                         **mapper_scores(regs, names, R_gt)})
    row = median_runs(runs, time.perf_counter() - t)
    row.update(extract_s_photo=stats["extract_s"] / len(names),
               match_s_pair=stats["match_s"] / len(pairs), pairs=len(pairs),
               matches=stats["matches"], load_s=stats["load_s"])
    return row


REFERENCES = {"reference": run_reference, "reference3": run_reference3, "hloc": run_hloc}


def run_default(folder: Path, R_gt: np.ndarray) -> tuple[dict, object]:
    from relpose_cli import api

    t = time.perf_counter()
    sol = api.solve(folder, find_boxes=True)  # the learned row's crops (`run_learned`)
    row = {"seconds": time.perf_counter() - t, **scores(sol.cameras.R, R_gt)}
    sources = [f.get("source") for f in sol.fields] if sol.fields else []
    row["kept"] = sum(s == "reconstruction" for s in sources)
    row["two_view"] = sum(s == "two-view" for s in sources)
    solver = sol.cameras.meta.get("solver", {})
    for key in ("colmap_mapper", "colmap_registered", "colmap_weak", "colmap_contradicted",
                "colmap_counts", "colmap_used", "two_view_pairs"):
        if key in solver:
            row[key] = solver[key]
    return row, sol


def run_learned(folder: Path, R_gt: np.ndarray, sol) -> dict:
    """The learned model alone, and its check's verdict on the default's weak cameras."""
    import torch

    from relpose_cli.data.folder import load_crops
    from relpose_cli.data.images import to_tensor
    from relpose_cli.inference import learned_check
    from relpose_cli.inference.options import SolveOptions
    from relpose_cli.inference.pipeline import build_scorer, solve_on
    from relpose_cli.model.weights import load_model

    t = time.perf_counter()
    model = load_model(None)
    ps = sol.photos
    images = to_tensor([c.image for c in load_crops(ps, model.image_size)])
    with torch.no_grad():
        scorer = build_scorer(model, images, SolveOptions(geometry="off"))
        R = solve_on(scorer, SolveOptions(geometry="off")).rotations.numpy()
    row = {"seconds": time.perf_counter() - t, **scores(R, R_gt)}
    recon = sol.reconstruction
    weak = list(getattr(recon, "weak", []) or []) if recon is not None else []
    if weak and len(recon.rotations) >= 3:
        registered = {k: torch.as_tensor(r) for k, r in recon.rotations.items()}
        with torch.no_grad():
            flagged = set(learned_check.contradicted_cameras(scorer, registered))
        right = wrong = 0
        for k in weak:
            off = camera_error(recon.rotations, R_gt, k) > 30.0
            right += (k in flagged) == off
            wrong += (k in flagged) != off
        row["check"] = {"weak": len(weak), "right": right, "wrong": wrong,
                        "flagged": sorted(int(k) for k in flagged & set(weak))}
    return row


def camera_error(rotations: dict, R_gt: np.ndarray, k: int) -> float:
    """Median error (degrees) of camera k's relative rotations to the other registered ones."""
    errs = []
    for j, Rj in rotations.items():
        if j == k:
            continue
        rel, rel_gt = rotations[k] @ Rj.T, R_gt[k] @ R_gt[j].T
        c = (np.trace(rel @ rel_gt.T) - 1) / 2
        errs.append(math.degrees(math.acos(float(np.clip(c, -1, 1)))))
    return float(np.median(errs)) if errs else 0.0


def run(args) -> None:
    import torch

    from relpose_cli.log import logger

    torch.set_num_threads(2)
    logger.setLevel("ERROR")
    done = set()
    if args.jsonl.is_file():
        for line in args.jsonl.read_text().splitlines():
            d = json.loads(line)
            done.add((d["set"], d["n"], d["draw"], d["method"]))
    print(machine_load(), flush=True)
    for spec in args.sets:
        label, root, masks = parse_set(spec, args.cache)
        src = load_photo_set(root, box="whole")
        R_all = {n: src.gt[n].R for n in src.names}
        for n in (int(v) for v in args.ns.split(",")):
            if n > len(src):
                continue
            for draw, idx in draws(len(src), n, args.draws, args.seed):
                names = [src.names[int(k)] for k in idx]
                R_gt = np.stack([R_all[m] for m in names])
                todo = [m for m in args.methods if (label, n, draw, m) not in done]
                if not todo:
                    continue
                with tempfile.TemporaryDirectory(prefix="relpose-battery-") as tmp:
                    folder = Path(tmp) / "set"
                    link_draw(root, names, masks, folder)
                    sol = None
                    for method in todo:
                        if method in REFERENCES:
                            row = REFERENCES[method](folder, masks, R_gt, names)
                        else:
                            if sol is None:  # the learned row needs the default's solution
                                drow, sol = run_default(folder, R_gt)
                            row = drow if method == "default" else run_learned(folder, R_gt, sol)
                        write(args.jsonl, label, n, draw, method, row)
                        done.add((label, n, draw, method))
                        print(f"{label} N={n} {draw} {method}: " + brief(method, row),
                              flush=True)


def again(args) -> None:
    """The reference pipeline `--runs` times on one draw: whether its registrations and Acc@30
    repeat (its extractor numbers the images as its threads finish, and the mappers depend on
    the ids)."""
    import pycolmap

    pycolmap.logging.minloglevel = 3
    label, root, masks = parse_set(args.set, args.cache)
    src = load_photo_set(root, box="whole")
    idx = dict(draws(len(src), args.n, 4, 0))[args.draw]
    names = [src.names[int(k)] for k in idx]
    R_gt = np.stack([src.gt[m].R for m in names])
    counts = []
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory(prefix="relpose-battery-") as tmp:
            link_draw(root, names, masks, Path(tmp) / "set")
            row = run_reference(Path(tmp) / "set", masks, R_gt, names)
        counts.append(tuple(f"{row[m]['registered']} at {100 * row[m]['acc30']:.1f} %"
                            for m in ("incremental", "global")))
    print(f"{label} N={args.n} {args.draw}: (incremental, global) registered at Acc@30 per run "
          f"{counts}")


def write(path: Path, label: str, n: int, draw: str, method: str, row: dict) -> None:
    with path.open("a") as fh:
        fh.write(json.dumps({"set": label, "n": n, "draw": draw, "method": method, **row},
                            default=float) + "\n")


def brief(method: str, row: dict) -> str:
    if method in REFERENCES:
        times = (f"; {row['extract_s_photo']:.2f} s a photo, {row['match_s_pair']:.2f} s a pair"
                 if "match_s_pair" in row else "")
        return " ".join(f"{m} {row[m]['registered']} reg Acc@30 {row[m]['acc30']:.2f}"
                        for m in MAPPERS) + f" ({row['seconds']:.0f} s{times})"
    extra = f" kept {row['kept']}" if "kept" in row else ""
    return f"Acc@30 {row['acc30']:.2f}{extra} ({row['seconds']:.0f} s)"


# ---------------------------------------------------------------- report


def mean_se(values: list[float]) -> str:
    v = np.asarray(values, float)
    if len(v) < 2:
        return f"{100 * v.mean():.0f}"
    return f"{100 * v.mean():.0f} ± {100 * v.std(ddof=1) / math.sqrt(len(v)):.0f}"


def accs(rows: list[dict]) -> str:
    """'Acc@30 (Acc@15)' of rows, each as mean ± standard error in %."""
    return (f"{mean_se([r['acc30'] for r in rows])} "
            f"({mean_se([r['acc15'] for r in rows])})")


def dense_best(row: dict, n: int) -> dict | None:
    """A reference row's better mapper entry by Acc@30 among the mappers registering at least
    80 % of the n photos (None: neither does)."""
    return max((row[m] for m in MAPPERS if row[m]["registered"] >= 0.8 * n),
               key=lambda e: e["acc30"], default=None)


def is_real(label: str) -> bool:
    """Whether a set label is a real capture: posed/ or a CO3D sequence."""
    return label.startswith("posed/") or label.split("/")[0] in CO3D


def hloc_columns(rows: dict, s: str, n: int, full: list[str]) -> tuple[str, float | None]:
    """The hloc reference's report columns on a cell's draws `full` (its Acc@30 (Acc@15), per
    draw the `dense_best` mapper, 0 where neither registers 80 %; registered inc / glob;
    median seconds), and the default's mean Acc@30 minus it on those draws (None: no rows)."""
    with_h = [d for d in full if (s, n, d, "hloc") in rows]
    if not with_h:
        return "– | – | –", None
    hl = [rows[(s, n, d, "hloc")] for d in with_h]
    best = [dense_best(r, n) or {"acc30": 0.0, "acc15": 0.0} for r in hl]
    sparse = sum(dense_best(r, n) is None for r in hl)
    col = accs(best) + (f" [{sparse} < 80 %]" if sparse else "")
    if len(hl) < len(full):
        col += f" [{len(hl)} of {len(full)} draws]"
    reg = " / ".join(f"{np.mean([r[m]['registered'] for r in hl]):.1f}" for m in MAPPERS)
    gap = (np.mean([rows[(s, n, d, "default")]["acc30"] for d in with_h])
           - np.mean([b["acc30"] for b in best]))
    return f"{col} | {reg} | {np.median([r['seconds'] for r in hl]):.0f}", float(gap)


def by_n_table(title: str, by_n: dict[int, list[float]]) -> None:
    """Cells by N where the default's mean Acc@30 is more than 2 points above / within 2 /
    below a reference's (`by_n`: the gaps)."""
    print(f"\nthe default against {title}, cells by N (mean Acc@30 more than 2 points above / "
          "within 2 / below):\n")
    print("| N | cells | beats | ties | loses |")
    print("|---|---|---|---|---|")
    for n, gaps in sorted(by_n.items()):
        g = np.asarray(gaps)
        print(f"| {n} | {len(g)} | {int((g > 0.02).sum())} | {int((abs(g) <= 0.02).sum())} | "
              f"{int((g < -0.02).sum())} |")


def report(files: list[Path]) -> None:
    """The per-cell table, the acceptance checks, and the default against the references."""
    rows: dict = {}
    for path in files:
        for line in path.read_text().splitlines():
            d = json.loads(line)
            rows[(d["set"], d["n"], d["draw"], d["method"])] = d
    cells = sorted({(s, n) for s, n, _, _ in rows}, key=lambda c: (c[0], c[1]))
    print("Acc@30 (Acc@15) (%, mean ± standard error over draws); registered / kept: mean "
          "cameras; seconds: median per draw\n")
    print("| set | N | draws | COLMAP inc | COLMAP global | learned | default | reg inc / glob"
          " / kept | s ref / default / learned | verdict | hloc | hloc reg inc / glob | "
          "s hloc |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    short, fewer, check = [], [], {"right": 0, "wrong": 0, "weak": 0}
    by_n: dict[int, list[float]] = {}  # default - the better COLMAP mapper, per cell
    by_n_hloc: dict[int, list[float]] = {}  # default - the hloc reference, per cell
    real: dict[int, list[float]] = {}  # the default's mean Acc@30 on the real cells
    median_of = 0  # draws whose SIFT columns are reference3's (the median of RUNS runs)
    for s, n in cells:
        ds = sorted({d for s2, n2, d, _ in rows if (s2, n2) == (s, n)})
        # a cell's draws with the reference and the default rows; the learned rows may be
        # missing from some where the learned model alone was too slow to run (N = 100): its
        # column then says on how many draws, and the default is held to it on those
        # (reference3's rows, where a draw has them, stand for its reference row)
        sift = {d: rows.get((s, n, d, "reference3")) or rows.get((s, n, d, "reference"))
                for d in ds}
        full = [d for d in ds if sift[d] is not None and (s, n, d, "default") in rows]
        if not full:
            continue
        ref = [sift[d] for d in full]
        median_of += sum((s, n, d, "reference3") in rows for d in full)
        dft = [rows[(s, n, d, "default")] for d in full]
        with_lrn = [d for d in full if (s, n, d, "learned") in rows]
        lrn = [rows[(s, n, d, "learned")] for d in with_lrn]
        for lr in lrn:
            for k in check:
                check[k] += lr.get("check", {}).get(k, 0)
        for d, r, f in zip(full, ref, dft, strict=True):
            best = max(r["incremental"]["registered"], r["global"]["registered"])
            if f["kept"] < best:
                fewer.append(f"{s} N={n} {d}: kept {f['kept']} < {best}")
        inc = [r["incremental"]["acc30"] for r in ref]
        glob = [r["global"]["acc30"] for r in ref]
        # per draw, the better COLMAP mapper among those registering >= 80 %
        dense = [None if (b := dense_best(r, n)) is None else b["acc30"] for r in ref]
        a_def = np.mean([f["acc30"] for f in dft])
        by_n.setdefault(n, []).append(a_def - max(np.mean(inc), np.mean(glob)))
        if is_real(s):
            real.setdefault(n, []).append(a_def)
        hloc, gap = hloc_columns(rows, s, n, full)
        if gap is not None:
            by_n_hloc.setdefault(n, []).append(gap)
        if sum(v is not None for v in dense) * 2 > len(dense):
            floor = np.mean([v if v is not None else 0.0 for v in dense]) - 0.02
            rule = "COLMAP"
        elif lrn:
            floor = np.mean([lr["acc30"] for lr in lrn]) - 0.05
            rule = "learned"
        else:
            floor, rule = 0.0, "nothing: no learned rows"
        held = a_def if rule != "learned" else np.mean(
            [rows[(s, n, d, "default")]["acc30"] for d in with_lrn])
        verdict = ("ok" if held >= floor else "SHORT") + f" (vs {rule})"
        if held < floor:
            short.append(f"{s} N={n}: default {100 * held:.0f} < {100 * floor:.0f} ({rule})")
        learned = accs(lrn) if lrn else "–"
        if lrn and len(lrn) < len(full):
            learned += f" [{len(lrn)} of {len(full)} draws]"
        seconds = " / ".join(f"{np.median([r['seconds'] for r in rs]):.0f}" if rs else "–"
                             for rs in (ref, dft, lrn))
        print(f"| {s} | {n} | {len(full)} | {accs([r['incremental'] for r in ref])} | "
              f"{accs([r['global'] for r in ref])} | {learned} | {accs(dft)}"
              f" | {np.mean([r['incremental']['registered'] for r in ref]):.1f} / "
              f"{np.mean([r['global']['registered'] for r in ref]):.1f} / "
              f"{np.mean([f['kept'] for f in dft]):.1f} | {seconds} | {verdict} | {hloc} |")
    print(f"\ndraws where the default keeps fewer cameras than the better COLMAP mapper "
          f"registers: {len(fewer)}")
    for line in fewer:
        print("  " + line)
    print(f"cells below the accuracy floor: {len(short)}")
    for line in short:
        print("  " + line)
    print(f"learned check on weak cameras: {check['weak']} weak, right {check['right']}, "
          f"wrong {check['wrong']}")
    if median_of:
        print(f"the SIFT columns on {median_of} draws: reference3's, each mapper's median of "
              f"{RUNS} runs by Acc@30")
    print("the default's mean Acc@30 on the real cells (posed/, CO3D): " + ", ".join(
        f"N = {n}: {100 * np.mean(real[n]):.1f} % ({len(real[n])} cells)"
        for n in (3, 5, 10) if n in real))
    by_n_table("the better COLMAP mapper", by_n)
    if by_n_hloc:
        by_n_table("the hloc reference (per draw the better mapper registering >= 80 %, else 0)",
                   by_n_hloc)


# ---------------------------------------------------------------- front ends by band


BANDS = ((0.0, 45.0), (45.0, 90.0), (90.0, 180.01))
MIN_INLIERS = 15  # the rule: a pair with fewer inliers counts as wrong


def angle(M: np.ndarray) -> float:
    """The rotation angle of M in degrees."""
    return math.degrees(math.acos(float(np.clip((np.trace(M) - 1) / 2, -1, 1))))


def draw_pairs(R: Sequence[np.ndarray], per_band: int, seed: int
               ) -> list[tuple[int, int, int]]:
    """(band, a, b) pairs, at most per_band a band, drawn at random among all pairs."""
    rng = np.random.default_rng(seed)
    out = []
    pairs = [(a, b) for a in range(len(R)) for b in range(a + 1, len(R))]
    for band, (lo, hi) in enumerate(BANDS):
        inside = [(a, b) for a, b in pairs if lo <= angle(R[b] @ R[a].T) < hi]
        for k in rng.permutation(len(inside))[:per_band]:
            out.append((band, *inside[k]))
    return out


def _sift(pycolmap, database: Path, images: Path, names, pairs_file: Path) -> dict:
    """COLMAP's SIFT on `names` and the pairs of `pairs_file`, verified with poses -> seconds."""
    from relpose_cli.inference.learned_geometry import pose_verification

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = 1000
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    pycolmap.extract_features(database, images, image_names=list(names),
                              camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    t1 = time.perf_counter()
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = pairs_file
    pycolmap.match_image_pairs(database, pairing_options=pairing,
                               verification_options=pose_verification(pycolmap, 0),
                               device=pycolmap.Device.cpu)
    return {"extract_s": t1 - t0, "match_s": time.perf_counter() - t1}


def pair_bands(folder: Path, frontends: Sequence[str], photos: int, per_band: int,
               seed: int = 0) -> list[dict]:
    """One row per (front end, band): pairs, Acc@15, Acc@30, median inliers, s/photo, s/pair."""
    import pycolmap

    from relpose_cli.inference.colmap_images import stage_images, write_images
    from relpose_cli.inference.learned_geometry import learned_database, two_view_rotations

    ps = load_photo_set(folder, box="whole")
    keep = [int(k) for k in np.linspace(0, len(ps), photos, endpoint=False)]
    keep = [k for k in keep if ps.names[k] in (ps.gt or {})]
    R = [ps.gt[ps.names[k]].R for k in keep]
    drawn = draw_pairs(R, per_band, seed)
    used = sorted({k for _, a, b in drawn for k in (a, b)})
    rows = []
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3
    try:
        with tempfile.TemporaryDirectory(prefix="relpose-bands-") as tmp:
            tmp_path = Path(tmp)
            images = tmp_path / "images"
            images.mkdir()
            paths = [ps.paths[keep[k]] for k in used]
            sizes = [ps.sizes[keep[k]] for k in used]
            staged = stage_images(images, paths, sizes, [ps.orientations[keep[k]] for k in used],
                                  list(range(len(used))), 1000)
            cameras = []
            for k, (w, h), (sx, sy) in zip(used, staged.sizes, staged.scales, strict=True):
                K = ps.gt[ps.names[keep[k]]].K
                cam = pycolmap.Camera.create_from_model_name(
                    pycolmap.INVALID_CAMERA_ID, "PINHOLE", 1.0, w, h)
                cam.params = [K[0, 0] / sx, K[1, 1] / sy, K[0, 2] / sx, K[1, 2] / sy]
                cam.has_prior_focal_length = True
                cameras.append(cam)
            base = tmp_path / "cameras.db"
            write_images(pycolmap, base, staged.names, cameras, range(len(used)))
            local = {k: i for i, k in enumerate(used)}
            pairs = [(local[a], local[b]) for _, a, b in drawn]
            pairs_file = tmp_path / "pairs.txt"
            pairs_file.write_text("".join(f"{staged.names[a]} {staged.names[b]}\n"
                                          for a, b in pairs))
            for fe in ["sift", *frontends]:
                db = tmp_path / f"{fe}.db"
                if fe == "sift":
                    db.write_bytes(base.read_bytes())
                    stats = _sift(pycolmap, db, images, staged.names, pairs_file)
                else:
                    stats = learned_database(pycolmap, fe, base, db, images, None,
                                             staged.names, [], 0, join=False, pairs=pairs)
                    if stats is None:
                        continue
                    stats["match_s"] = stats["match_s"] + stats["verify_s"]
                found = two_view_rotations(pycolmap, db)
                rows += _band_rows(fe, folder.name, drawn, pairs, staged.names, R, found,
                                   stats["extract_s"] / len(used), stats["match_s"] / len(pairs))
    finally:
        pycolmap.logging.minloglevel = level
    return rows


def _band_rows(fe, set_name, drawn, pairs, names, R, found, per_photo, per_pair) -> list[dict]:
    rows = []
    for band, (lo, hi) in enumerate(BANDS):
        errors, inliers = [], []
        for (b_, a, b), (ia, ib) in zip(drawn, pairs, strict=True):
            if b_ != band:
                continue
            got = found.get((names[ia], names[ib]))
            ok = got is not None and got[0] is not None and got[1] >= MIN_INLIERS
            errors.append(angle(got[0].T @ (R[b] @ R[a].T)) if ok else 180.0)
            inliers.append(0 if got is None else got[1])
        if errors:
            e = np.asarray(errors)
            rows.append({"set": set_name, "frontend": fe, "band": f"{lo:.0f}-{min(hi, 180):.0f}",
                         "pairs": len(e), "acc15": float(np.mean(e < 15)),
                         "acc30": float(np.mean(e < 30)),
                         "inliers": float(np.median(inliers)),
                         "s_photo": per_photo, "s_pair": per_pair})
    return rows


def set_variants(folder: Path, n: int, frontend: str, seed: int = 0) -> list[dict]:
    """N evenly spaced photos of the set: SIFT alone, the learned matches joined to SIFT's, and
    the learned matches alone (every pair) -> a row each."""
    from relpose_cli.inference import learned_geometry
    from relpose_cli.inference.colmap_engine import reconstruct

    ps = load_photo_set(folder, box="whole")
    keep = [int(k) for k in np.linspace(0, len(ps), n, endpoint=False)]
    paths = [ps.paths[k] for k in keep]
    sizes = [ps.sizes[k] for k in keep]
    truth = [ps.gt[ps.names[k]].R for k in keep]
    rows = []
    for label, fe, join in (("sift", None, True), ("joined", frontend, True),
                            ("separate", frontend, False)):
        old = learned_geometry.JOIN
        learned_geometry.JOIN = join
        try:
            t = time.perf_counter()
            rec = reconstruct(paths, sizes, orientations=[ps.orientations[k] for k in keep],
                              seed=seed, frontend=fe)
            seconds = time.perf_counter() - t
        finally:
            learned_geometry.JOIN = old
        reg = sorted(rec.rotations)
        e = np.array([angle((rec.rotations[b] @ rec.rotations[a].T).T @ (truth[b] @ truth[a].T))
                      for a in reg for b in reg if a < b])
        all_pairs = n * (n - 1) / 2
        rows.append({"set": folder.name, "n": n, "variant": label, "registered": len(reg),
                     "mapper": rec.mapper, "acc15": float(np.sum(e < 15) / all_pairs),
                     "acc30": float(np.sum(e < 30) / all_pairs),
                     "acc30_registered": float(np.mean(e < 30)) if len(e) else float("nan"),
                     "seconds": seconds, "learned_s": rec.learned.get("total_s", 0.0),
                     "learned_pairs": rec.learned.get("pairs", 0)})
    return rows


def bands(args) -> None:
    """The front ends' two-view rotations by band, and the ways to use learned matches."""
    frontends = [f for f in args.frontends.split(",") if f]
    print(machine_load())
    print("| set | front end | band (deg) | pairs | Acc@15 | Acc@30 | median inliers | "
          "s / photo | s / pair |")
    print("|---|---|---|---|---|---|---|---|---|")
    for spec in args.sets if args.per_band > 0 else []:  # --per-band 0: the sets' table only
        folder = Path(spec)
        t = time.perf_counter()
        for row in pair_bands(folder, frontends, args.photos, args.per_band, args.seed):
            print(f"| {row['set']} | {row['frontend']} | {row['band']} | {row['pairs']} | "
                  f"{row['acc15']:.2f} | {row['acc30']:.2f} | {row['inliers']:.0f} | "
                  f"{row['s_photo']:.2f} | {row['s_pair']:.2f} |", flush=True)
        print(f"<!-- {folder.name}: {time.perf_counter() - t:.0f} s, {machine_load()} -->")
    ns = [int(n) for n in args.sets_n.split(",") if n]
    if not ns:
        return
    print("\n| set | N | variant | registered | mapper | Acc@15 | Acc@30 | Acc@30 registered | "
          "s | learned s | learned pairs |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for spec in args.sets:
        for n in ns:
            for row in set_variants(Path(spec), n, frontends[0], args.seed):
                print(f"| {row['set']} | {n} | {row['variant']} | {row['registered']} | "
                      f"{row['mapper']} | {row['acc15']:.2f} | {row['acc30']:.2f} | "
                      f"{row['acc30_registered']:.2f} | {row['seconds']:.1f} | "
                      f"{row['learned_s']:.1f} | {row['learned_pairs']} |", flush=True)
            print(f"<!-- {machine_load()} -->")


# ---------------------------------------------------------------- reach


def reach(args) -> None:
    """What geometry of a given reach could give (issue 47): per cell, the mean over its draws
    of the share of ordered pairs joined by a chain of pairs whose true angle is below the
    reach (right, as a joint solve would chain them), the other pairs at the draw's learned
    rate (its `learned` row in --rows); optimistic twice (no matcher is right on every pair
    in reach, and the learned rate on far pairs is below its overall rate)."""
    from scipy.sparse.csgraph import connected_components

    rows = {}
    for f in args.rows:
        for line in f.read_text().splitlines():
            d = json.loads(line)
            rows[d["set"], d["n"], d["draw"], d["method"]] = d
    limits = [float(v) for v in args.reach.split(",")]
    cells = []  # a cell's means: default, learned, the share within each reach, each estimate
    for spec in args.sets:
        label, root, _ = parse_set(spec, args.cache)
        src = load_photo_set(root, box="whole")
        for n in (int(v) for v in args.ns.split(",")):
            if n > len(src):
                continue
            off = ~np.eye(n, dtype=bool)
            per_draw = []
            for draw, idx in draws(len(src), n, args.draws, args.seed):
                R = [src.gt[src.names[int(k)]].R for k in idx]
                A = np.array([[angle(R[j] @ R[i].T) for j in range(n)] for i in range(n)])
                rate = rows[label, n, draw, "learned"]["acc30"]
                within, estimate = [], []
                for t in limits:
                    _, comp = connected_components(A < t, directed=False)
                    chained = (comp[:, None] == comp[None, :])[off].mean()
                    within.append((A < t)[off].mean())
                    estimate.append(chained + (1 - chained) * rate)
                per_draw.append([rows[label, n, draw, "default"]["acc30"], rate, *within,
                                 *estimate])
            cells.append(np.mean(per_draw, axis=0))
    m = 100 * np.mean(cells, axis=0)
    print(f"{len(cells)} cells: default {m[0]:.1f} %, learned alone {m[1]:.1f} % (mean Acc@30 "
          "of the rows)\n")
    print("| reach | pairs within it | estimate of the mean Acc@30 |")
    print("|---|---|---|")
    for k, t in enumerate(limits):
        print(f"| {t:g}° | {m[2 + k]:.1f} % | {m[2 + len(limits) + k]:.1f} % |")


# ---------------------------------------------------------------- renders


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="render the walk-around and turntable captures")
    r.add_argument("out", type=Path)
    r.add_argument("--views", type=int, default=50)
    p = sub.add_parser("run", help="run the battery's cells")
    p.add_argument("sets", nargs="+")
    p.add_argument("--jsonl", type=Path, required=True)
    p.add_argument("--ns", default="3,5,10,20")
    p.add_argument("--draws", type=int, default=4, help="random draws besides uniform")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", default=",".join(METHODS),
                   help="of reference, default, learned, reference3, hloc")
    p.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "relpose-battery")
    q = sub.add_parser("report", help="the tables from --jsonl rows")
    q.add_argument("files", type=Path, nargs="+")
    a = sub.add_parser("again", help="the reference pipeline several times on one draw")
    a.add_argument("set")
    a.add_argument("n", type=int)
    a.add_argument("draw", help='"uniform" or "random K"')
    a.add_argument("--runs", type=int, default=6)
    a.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "relpose-battery")
    b = sub.add_parser("bands", help="front ends by band of the true angle (issue 47)")
    b.add_argument("sets", nargs="+", help="posed sets: images/ and cameras_gt.json")
    b.add_argument("--frontends", default="xfeat+lighterglue")
    b.add_argument("--photos", type=int, default=16, help="evenly spaced photos a set")
    b.add_argument("--per-band", type=int, default=10)
    b.add_argument("--sets-n", default="", help="N for the joined / separate comparison")
    b.add_argument("--seed", type=int, default=0)
    c = sub.add_parser("reach", help="what geometry of a given reach could give (issue 47)")
    c.add_argument("sets", nargs="+")
    c.add_argument("--rows", type=Path, nargs="+", required=True, help="battery rows (jsonl)")
    c.add_argument("--ns", default="3,5,10")
    c.add_argument("--reach", default="45,60,90", help="degrees")
    c.add_argument("--draws", type=int, default=4)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "relpose-battery")
    args = ap.parse_args()
    if args.cmd == "reach":
        reach(args)
    elif args.cmd == "bands":
        bands(args)
    elif args.cmd == "render":
        from captures import render_all

        render_all(args.out, args.views)
    elif args.cmd == "run":
        args.methods = [m for m in args.methods.split(",") if m]
        unknown = set(args.methods) - set(METHODS) - set(REFERENCES)
        if unknown:
            raise SystemExit(f"unknown --methods {sorted(unknown)}")
        args.cache.mkdir(parents=True, exist_ok=True)
        run(args)
    elif args.cmd == "again":
        again(args)
    else:
        report(args.files)


if __name__ == "__main__":
    main()
