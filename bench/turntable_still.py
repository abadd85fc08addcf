"""Still-background turntable: does geometry follow the object or the room?

A turntable capture: the camera and a textured background stand still while the object turns
about its vertical axis. In the object's frame that is a camera orbiting the object at one
elevation, but the background is the same picture in every frame, so features on it say "the
camera never moved". `render` writes such a photo folder (images/, masks/ = the render's
alpha, cameras_gt.json with R the camera rotation in the object frame, OpenCV world-to-camera);
`main` then runs `colmap_engine.reconstruct` with geometry only (no learned model) three ways,
through the same `load_photo_set` path `relpose solve` uses:

    whole  whole images (no boxes, no masks);
    box    the square crop boxes of the mask boxes (`folder.crop_boxes`);
    mask   the object masks (`PhotoSet.mask_paths`, what `folder.keypoint_region` gives on a
           still background), grown or shrunk by `--margins`
           (default `colmap_engine.MASK_MARGIN`, a 2% shrink);

and scores the ordered pairs of registered images (relative rotations R_j R_i^T against the
truth): Acc@15, Acc@30, the median predicted relative angle (≈ 0 when it follows the room), the
share of images registered and seconds. `--posed` scores real posed folders (masks/ and
cameras_gt.json) the same way. Needs the meshes in ../shared/meshes and headless GL.

    nice python bench/turntable_still.py --out /tmp/turntable_still --seeds 0,1,2 \
        --margins=-0.02,0,0.02 --md /tmp/turntable_still.md
    nice python bench/turntable_still.py --objects '' --posed ../shared/photos/posed/gold_cape \
        --margins=-0.02,0,0.02
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from relpose_cli.inference.colmap_engine import MASK_MARGIN  # noqa: E402
from relpose_cli.synthetic.procedural import tex_label  # noqa: E402

# Held-out (val / test) meshes whose print COLMAP solves over 360° with nothing behind them
# (`--background black`); boxes printed alike on opposite sides (the Pepsi or Swiss Miss
# packs) fail even so, which says nothing about the background.
OBJECTS = ("gso/Perricone_MD_Chia_Serum", "gso/JarroDophilusFOS_Value_Size",
           "gso/Little_Debbie_Donut_Sticks_6_cake_donuts_10_oz_total",
           "gso/Crayola_Crayons_Washable_24_crayons")
SUPERSAMPLE = 2  # render at twice the frame size, then area-downsample (antialiasing)


def poster(rng: np.random.Generator, size: int, tiles: int = 4) -> np.ndarray:
    """A fixed textured background (size, size, 3) uint8: a wall of the project's procedural
    'product labels' (letters, bands, shapes), which SIFT matches as readily as a photo."""
    side = -(-size // tiles)
    rows = [np.concatenate([tex_label(rng, side) for _ in range(tiles)], 1) for _ in range(tiles)]
    return np.ascontiguousarray(np.concatenate(rows, 0)[:size, :size])


def wallpaper(size: int) -> np.ndarray | None:
    """The first photo under /usr/share/backgrounds or /usr/share/wallpapers (Debian wallpaper
    packages), centre-cropped square and resized to `size`; None when there is none."""
    from relpose_cli.synthetic.sequences import _photo, _photo_paths

    for path in _photo_paths():
        img = _photo(path)
        if img is not None:
            return _square(img, size)
    return None


def _square(img: np.ndarray, size: int) -> np.ndarray:
    h, w = img.shape[:2]
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    return cv2.resize(np.ascontiguousarray(img[y0:y0 + s, x0:x0 + s, :3]), (size, size),
                      interpolation=cv2.INTER_AREA)


def load_background(spec: str, size: int, seed: int) -> tuple[np.ndarray, str]:
    """`spec`: "auto" (a wallpaper photo if installed, else the poster), "poster", "black" (the
    object alone: a reference) or a picture file -> (size, size, 3) uint8 and what it is."""
    if spec == "black":
        return np.zeros((size, size, 3), np.uint8), "black (no background features)"
    if spec not in ("auto", "poster"):
        return _square(np.asarray(Image.open(spec).convert("RGB")), size), Path(spec).name
    if spec == "auto":
        img = wallpaper(size)
        if img is not None:
            return img, "wallpaper photo"
    return poster(np.random.default_rng(seed), size), "procedural label poster"


def orbit_rotation(azimuth: float, elevation: float) -> np.ndarray:
    """R_cam_from_object of a camera at (azimuth, elevation) looking at the object's centre,
    image up = object +Z: the still camera after the object turned by -azimuth."""
    from relpose_cli.synthetic.sequences import look_at_np

    c = np.array([math.cos(elevation) * math.cos(azimuth),
                  math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
    return look_at_np(c, np.array([0.0, 0.0, 1.0]))


def render(obj_name: str, out: Path, views: int, frame: int = 512, elevation: float = 20.0,
           background: np.ndarray | None = None, distance: float = 2.6,
           fill: float = 0.9) -> list[np.ndarray]:
    """Render `views` frames, evenly spaced over 360°, of mesh `obj_name` turning in front of
    the fixed `background` into out/images, out/masks, out/cameras_gt.json -> the truth R."""
    from relpose_cli.synthetic.objects import list_objects, load_object
    from relpose_cli.synthetic.render import Lights
    from relpose_cli.synthetic.sequences import frame_camera, render_frame

    specs = [o for v in list_objects().values() for o in v if o.name == obj_name]
    if not specs:
        raise SystemExit(f"{obj_name} is not among the meshes in ../shared/meshes")
    ro = load_object(specs[0])
    big = frame * SUPERSAMPLE
    bg = np.zeros((big, big, 3), np.float32) if background is None else cv2.resize(
        background, (big, big), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    light_cam = np.array([[0.3, -0.6, -0.74], [-0.7, -0.2, -0.68]])  # still, in the camera frame
    for d in ("images", "masks"):
        (out / d).mkdir(parents=True, exist_ok=True)
    frames, Rs = [], []
    for v in range(views):
        R = orbit_rotation(2 * math.pi * v / views, math.radians(elevation))
        cam = frame_camera(R, distance, big, fill)
        # the lights stand still with the camera, so they turn in the object's frame
        lights = Lights(light_cam @ R, np.array([[0.75] * 3, [0.3] * 3]), np.full(3, 0.35))
        img, alpha = render_frame(ro, cam, lights, bg)
        img = cv2.resize(np.clip(img, 0, 255), (frame, frame), interpolation=cv2.INTER_AREA)
        alpha = cv2.resize(alpha, (frame, frame), interpolation=cv2.INTER_AREA)
        name = f"{v:02d}.png"
        Image.fromarray(np.round(img).astype(np.uint8)).save(out / "images" / name)
        Image.fromarray(np.round(alpha * 255).astype(np.uint8)).save(out / "masks" / name)
        K = cam.K / SUPERSAMPLE
        K[2, 2] = 1.0
        frames.append({"file": f"images/{name}", "width": frame, "height": frame,
                       "K": K.tolist(), "R": R.tolist(), "t": [0.0, 0.0, distance]})
        Rs.append(R)
    doc = {"convention": "opencv world-to-camera: x_cam = R @ X_world + t (world = object)",
           "frames": frames}
    (out / "cameras_gt.json").write_text(json.dumps(doc))
    return Rs


def _angle(M: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(M) - 1) / 2, -1, 1))))


def score(rotations: dict[int, np.ndarray], truth: list[np.ndarray]) -> dict[str, float]:
    """Acc@15 / Acc@30 and the median predicted relative angle over ordered registered pairs."""
    keys = sorted(rotations)
    errors, angles = [], []
    for i in keys:
        for j in keys:
            if i != j:
                pred = rotations[j] @ rotations[i].T
                errors.append(_angle(pred.T @ (truth[j] @ truth[i].T)))
                angles.append(_angle(pred))
    if not errors:
        return {"acc15": float("nan"), "acc30": float("nan"), "median_angle": float("nan"),
                "pairs": 0}
    e = np.asarray(errors)
    return {"acc15": float(np.mean(e < 15)), "acc30": float(np.mean(e < 30)),
            "median_angle": float(np.median(angles)), "pairs": len(errors)}


def solve(folder: Path, n: int, mode: str, margin: float, seed: int) -> dict:
    """Reconstruct n evenly spaced photos of a posed folder with masks one way -> scores."""
    from relpose_cli.data.folder import crop_boxes, load_photo_set
    from relpose_cli.inference.colmap_engine import reconstruct

    ps = load_photo_set(folder)  # finds masks/ and takes the boxes from them, as `solve` does
    keep = [round(k * len(ps) / n) for k in range(n)]
    paths = [ps.paths[k] for k in keep]
    sizes = [ps.sizes[k] for k in keep]
    boxes = masks = None
    if mode == "box":
        boxes = [crop_boxes(ps)[k] for k in keep]
    elif mode == "mask":
        masks = [ps.mask_paths[k] for k in keep]
    t0 = time.perf_counter()
    rec = reconstruct(paths, sizes, boxes, [ps.orientations[k] for k in keep], seed=seed,
                      masks=masks, mask_margin=margin)
    seconds = time.perf_counter() - t0
    truth = [ps.gt[ps.names[k]].R for k in keep]
    out = score(rec.rotations, truth)
    out.update(registered=len(rec.rotations) / n, seconds=seconds)
    return out


def _fmt(x: float, digits: int = 2) -> str:
    return "–" if x != x else f"{x:.{digits}f}"


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else math.nan


def _label(mode: str, margin: float | None) -> str:
    return mode if margin is None else f"mask {margin * 100:+g}%"


def tables(rows: list[dict], views: list[int], runs: list[tuple[str, float | None]]) -> str:
    """Markdown: one row per (object, N, features) over the seeds, then the means per
    (N, features) over objects and seeds. Acc: mean over the runs that registered a pair."""
    head = ("| object | N | features | Acc@15 | Acc@30 | median pred. angle (°) | registered "
            "| runs with pairs | seconds |\n|---|---|---|---|---|---|---|---|---|")
    lines, summary = [head], ["| N | features | Acc@15 | Acc@30 | registered | runs with pairs |",
                              "|---|---|---|---|---|---|"]
    objects = list(dict.fromkeys(r["object"] for r in rows))

    def line(sel: list[dict]) -> tuple[str, str, str, str, str]:
        ok = [r for r in sel if r["pairs"]]
        return (_fmt(_mean([r["acc15"] for r in ok])), _fmt(_mean([r["acc30"] for r in ok])),
                _fmt(_mean([r["median_angle"] for r in ok]), 1),
                f"{_mean([r['registered'] for r in sel]):.2f}", f"{len(ok)}/{len(sel)}")

    for obj in objects:
        for n in views:
            for mode, margin in runs:
                sel = [r for r in rows if r["object"] == obj and r["n"] == n
                       and r["mode"] == mode and r["margin"] == margin]
                a15, a30, med, reg, ok = line(sel)
                secs = _mean([r["seconds"] for r in sel])
                lines.append(f"| {obj[:28]} | {n} | {_label(mode, margin)} | {a15} | {a30} | "
                             f"{med} | {reg} | {ok} | {secs:.1f} |")
    for n in views:
        for mode, margin in runs:
            sel = [r for r in rows if r["n"] == n and r["mode"] == mode and r["margin"] == margin]
            a15, a30, _, reg, ok = line(sel)
            summary.append(f"| {n} | {_label(mode, margin)} | {a15} | {a30} | {reg} | {ok} |")
    return "\n".join(summary + [""] + lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/turntable_still"),
                    help="folder for the rendered photo sets (one subfolder per object)")
    ap.add_argument("--objects", default=",".join(OBJECTS),
                    help="comma-separated mesh names to render ('' for none)")
    ap.add_argument("--render-views", type=int, default=20, help="frames rendered over 360°")
    ap.add_argument("--views", default="10,20", help="N views solved (evenly spaced subsets)")
    ap.add_argument("--frame", type=int, default=512)
    ap.add_argument("--elevation", type=float, default=20.0, help="degrees")
    ap.add_argument("--background", default="auto",
                    help="auto (a wallpaper photo if installed, else poster), poster, black, "
                         "or a picture file")
    ap.add_argument("--modes", default="whole,box,mask")
    ap.add_argument("--margins", default=str(MASK_MARGIN),
                    help="mask margins (share of the long side; < 0 shrinks) for the mask mode; "
                         "write --margins=-0.02,0 for negative ones")
    ap.add_argument("--posed", default="",
                    help="comma-separated photo folders with masks/ and cameras_gt.json to score "
                         "as they are (e.g. ../shared/photos/posed/gold_cape)")
    ap.add_argument("--seeds", default="0", help="COLMAP seeds (RANSAC, mapper) per setting")
    ap.add_argument("--md", type=Path, help="also write the tables (and the machine's load) here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    objects = [o for o in args.objects.split(",") if o]
    views = [int(v) for v in args.views.split(",")]
    margins = [float(m) for m in args.margins.split(",")]
    seeds = [int(v) for v in args.seeds.split(",")]
    bg, bg_what = load_background(args.background, args.frame, 0)
    runs: list[tuple[str, float | None]] = []
    for mode in args.modes.split(","):
        runs += [(mode, m) for m in margins] if mode == "mask" else [(mode, None)]
    rows = []
    t0 = time.perf_counter()
    sets = [(o.split("/")[-1], args.out / o.replace("/", "_"), o) for o in objects]
    sets += [(Path(f).name, Path(f), None) for f in args.posed.split(",") if f]
    for name, folder, obj in sets:
        if obj is not None:
            truth = render(obj, folder, args.render_views, args.frame, args.elevation, bg)
            print(f"rendered {obj}: {len(truth)} views in {folder}", flush=True)
        for n in views:
            for mode, margin in runs:
                for seed in seeds:
                    r = solve(folder, n, mode, margin or 0.0, seed)
                    r.update(object=name, n=n, mode=mode, margin=margin, seed=seed)
                    rows.append(r)
                    print(json.dumps(r), flush=True)
    table = tables(rows, views, runs)
    print(table)
    if args.md:
        load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
        cmd = " ".join(["python", "bench/turntable_still.py", *sys.argv[1:]])
        args.md.write_text(
            f"## Measured (written by `{cmd}`)\n\n"
            + (f"Background: {bg_what}, the same picture in every frame; {args.render_views} "
               f"frames of {args.frame} px over 360° at {args.elevation:g}° elevation. "
               if objects else "")
            + f"Posed folders: {args.posed or 'none'}; N evenly spaced; geometry only (pycolmap "
            f"{_pycolmap_version()}, global mapper), seeds "
            f"{args.seeds}. Acc@15/30: over the ordered pairs of registered images, averaged "
            f"over the runs that registered any; 'median pred. angle': the median predicted "
            f"relative rotation (0 = the room's; the truth's median is about 90° at full "
            f"registration); registered: share of the N images, over all runs. "
            f"{time.perf_counter() - t0:.0f} s in all; load at the end: `{load}`.\n\n"
            f"{table}\n")


def _pycolmap_version() -> str:
    try:
        import pycolmap
    except ImportError:
        return "missing"
    return str(pycolmap.__version__)


if __name__ == "__main__":
    main()
