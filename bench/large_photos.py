"""Peak memory and time of `relpose solve` on a 48 MP copy of a photo set against its 12 MP copy.

    python bench/large_photos.py [--folder ../shared/photos/posed/gold_cape] [--n 5] [--runs 3]
                                 [--tmp /tmp/relpose-large] [--pythonpath DIR]
                                 [--solve-args "--geometry only"]

N evenly spaced photos of the folder are upscaled (Pillow LANCZOS) to 12 MP (3464 px square for
the 1000-px gold_cape frames, so below `images.LARGE_SIDE`: decoded in full, as any phone photo)
and to 48 MP (6928 px: decoded at the size each step needs), written as JPEG quality 92 with the
ground truth alongside, once, into --tmp. Each run is a fresh `relpose solve DIR --out ...`
under /usr/bin/time (peak resident set size, wall time, CPU time = user + system, which a
loaded machine disturbs less than the wall time); the two sizes alternate, run after run,
so a change of the machine's load hits both alike, and the load average is printed with each
run. --pythonpath runs another checkout's package (e.g. the main branch, for the numbers before
the change); --solve-args adds options to every solve (`--geometry only` leaves out the torch
import and the model, whose memory otherwise dominates the peak). Prints per size the mean
and standard error over the runs and the 48/12 ratios. --steps also times, each in a fresh
process, the two steps that decode the photos: the network crops (`folder.load_crops`, whole
images, 160 px) and the reconstruction (`colmap_engine.reconstruct`), with their own peak
memory above the process's start.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

from PIL import Image

SIDES = {"12MP": 3464, "48MP": 6928}
Image.MAX_IMAGE_PIXELS = None


def build(folder: Path, n: int, root: Path) -> dict[str, Path]:
    """The 12 MP and 48 MP copies of N evenly spaced photos of `folder` (made once)."""
    src = folder / "images" if (folder / "images").is_dir() else folder
    photos = sorted(p for p in src.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    pick = [photos[round(k * (len(photos) - 1) / max(n - 1, 1))] for k in range(n)]
    gt = folder / "cameras_gt.json"
    out = {}
    for label, side in SIDES.items():
        dst = root / label
        out[label] = dst
        if (dst / "done").is_file():
            continue
        shutil.rmtree(dst, ignore_errors=True)
        (dst / "images").mkdir(parents=True)
        frames = []
        for p in pick:
            im = Image.open(p).convert("RGB")
            s = side / max(im.size)
            big = im.resize((round(im.width * s), round(im.height * s)), Image.Resampling.LANCZOS)
            big.save(dst / "images" / f"{p.stem}.jpg", quality=92)
            frames.append((p.name, f"{p.stem}.jpg", s))
        if gt.is_file():
            doc = json.loads(gt.read_text())
            by_file = {Path(f["file"]).name: f for f in doc["frames"]}
            keep = []
            for old, new, s in frames:
                if old in by_file:
                    f = dict(by_file[old])
                    f["file"] = f"images/{new}"
                    f["width"], f["height"] = round(f["width"] * s), round(f["height"] * s)
                    f["K"] = [[v * s for v in f["K"][0]], [v * s for v in f["K"][1]],
                              f["K"][2]]
                    keep.append(f)
            (dst / "cameras_gt.json").write_text(json.dumps({**doc, "frames": keep}))
        (dst / "done").write_text("")
    return out


def run(folder: Path, out: Path, pythonpath: str | None, extra: list[str]
        ) -> tuple[float, float, float, str]:
    """(peak RSS MiB, wall s, CPU s, accuracy line) of one `relpose solve` in a fresh
    process."""
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    cmd = ["/usr/bin/time", "-f", "TIME %M %e %U %S", sys.executable, "-m", "relpose_cli", "solve",
           str(folder), "--out", str(out), *extra]
    # cwd: not a checkout, so `python -m` imports the package PYTHONPATH names, not the cwd's
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=out.parent)
    if res.returncode != 0:
        raise SystemExit(f"failed: {' '.join(cmd)}\n{res.stderr[-3000:]}")
    line = [ln for ln in res.stderr.splitlines() if ln.startswith("TIME ")][-1].split()
    acc = next((ln.strip() for ln in res.stdout.splitlines() if "Acc@" in ln), "")
    return int(line[1]) / 1024, float(line[2]), float(line[3]) + float(line[4]), acc


STEP = """
import resource, sys, time
import relpose_cli
print(relpose_cli.__file__, file=sys.stderr)
from relpose_cli.data.folder import load_crops, load_photo_set
from relpose_cli.inference.colmap_engine import reconstruct
step, folder = sys.argv[1], sys.argv[2]
ps = load_photo_set(folder, box="whole")
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
t, c = time.perf_counter(), time.process_time()
if step == "crops":
    load_crops(ps, 160)
else:
    reconstruct(ps.paths, ps.sizes, orientations=ps.orientations)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(time.perf_counter() - t, time.process_time() - c, peak - base)
"""


def run_step(step: str, folder: Path, pythonpath: str | None) -> tuple[float, float, float]:
    """(wall s, CPU s, peak MiB above the start) of one photo-decoding step, fresh process."""
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    res = subprocess.run([sys.executable, "-c", STEP, step, str(folder)], capture_output=True,
                         text=True, env=env, cwd=folder.parent)
    if res.returncode != 0:
        raise SystemExit(f"step {step} failed:\n{res.stderr[-3000:]}")
    wall, cpu, peak = (float(v) for v in res.stdout.split()[-3:])
    return wall, cpu, peak


def _mean_se(xs: list[float]) -> str:
    m = statistics.fmean(xs)
    se = statistics.stdev(xs) / math.sqrt(len(xs)) if len(xs) > 1 else float("nan")
    return f"{m:8.1f} ± {se:5.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--folder", type=Path, default=Path(__file__).resolve().parents[2]
                    / "shared" / "photos" / "posed" / "gold_cape")
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--tmp", type=Path, default=Path("/tmp/relpose-large"))
    ap.add_argument("--pythonpath", default=None)
    ap.add_argument("--solve-args", default="", help="more `relpose solve` options")
    ap.add_argument("--steps", action="store_true", help="also time the decoding steps alone")
    ap.add_argument("--steps-only", action="store_true", help="only the decoding steps")
    args = ap.parse_args()
    if not args.folder.is_dir():
        raise SystemExit(f"photo folder not found: {args.folder}")
    sets = build(args.folder, args.n, args.tmp)
    stats: dict[str, dict[str, list[float]]] = {k: {"mem": [], "time": [], "cpu": []}
                                                for k in sets}
    if args.steps_only:
        args.steps = True
    env = dict(os.environ, **({"PYTHONPATH": args.pythonpath} if args.pythonpath else {}))
    package = subprocess.run([sys.executable, "-c", "import relpose_cli; print(relpose_cli."
                              "__file__)"], capture_output=True, text=True, env=env,
                             cwd=args.tmp).stdout.strip()
    print(f"{args.n} photos of {args.folder.name}; package {package}; {os.cpu_count()} cores; "
          f"solve options: {args.solve_args or 'default'}")
    for r in range(0 if args.steps_only else args.runs):
        for label, folder in sets.items():
            load = os.getloadavg()[0]
            mem, wall, cpu, acc = run(folder, args.tmp / f"cams_{label}.json",
                                      args.pythonpath, args.solve_args.split())
            stats[label]["mem"].append(mem)
            stats[label]["time"].append(wall)
            stats[label]["cpu"].append(cpu)
            print(f"run {r + 1} {label}: peak {mem:7.0f} MiB, wall {wall:6.1f} s, CPU {cpu:6.1f}"
                  f" s, load {load:.2f}  {acc}", flush=True)
    if args.steps_only:
        _steps(args, sets)
    else:
        _summary(args, stats, sets)


def _summary(args, stats: dict, sets: dict[str, Path]) -> None:
    """The solve table and ratios, then the steps when asked."""
    print(f"\n{'':6} {'peak MiB (mean ± se)':>22} {'wall s (mean ± se)':>22} "
          f"{'CPU s (mean ± se)':>22}")
    for label, s in stats.items():
        print(f"{label:6} {_mean_se(s['mem']):>22} {_mean_se(s['time']):>22} "
              f"{_mean_se(s['cpu']):>22}")
    a, b = stats["48MP"], stats["12MP"]

    def ratio(key: str) -> str:
        return f"{statistics.fmean(a[key]) / statistics.fmean(b[key]):.2f}x"

    print(f"48MP / 12MP: memory {ratio('mem')}, wall time {ratio('time')}, CPU time "
          f"{ratio('cpu')} (target <= 1.3x); load now {os.getloadavg()[0]:.2f}")
    if args.steps:
        _steps(args, sets)


def _steps(args, sets: dict[str, Path]) -> None:
    """Each photo-decoding step alone, per size."""
    print("\nsteps alone (mean ± se over the runs): wall s, CPU s, peak MiB above the start")
    for step in ("crops", "reconstruct"):
        for label, folder in sets.items():
            rows = [run_step(step, folder, args.pythonpath) for _ in range(args.runs)]
            cols = [_mean_se([r[i] for r in rows]) for i in range(3)]
            print(f"{step:11} {label}: wall {cols[0]} s, CPU {cols[1]} s, peak {cols[2]} MiB "
                  f"(load {os.getloadavg()[0]:.2f})", flush=True)


if __name__ == "__main__":
    main()
