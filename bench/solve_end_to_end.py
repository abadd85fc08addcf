"""Wall time of the whole `relpose solve` command beside COLMAP's pipeline and the torch import.

    python bench/solve_end_to_end.py FOLDER [FOLDER ...] [--n 5,20] [--runs 3] [--weights PATH]

Each folder is a photo set (images/ or images directly, optional masks/, cameras_gt.json). With
--n, N evenly spaced photos of it are linked into a temporary folder (masks kept). Every row is
a fresh process, timed from start to exit:
- `relpose solve` with the default geometry (auto: pycolmap's reconstruction, the learned
  model only where it leaves photos out) and with --geometry off (learned only; --modes);
- the reference pipeline on the same photos, what people run (pycolmap 4.2 with its defaults
  except SIFT on at most 1000 px: extraction, exhaustive matching, the incremental mapper;
  whole images, one camera per image; `eval.colmap_baseline.run_colmap_mappers`);
- the floor: `python -c "import torch"`;
- under each solve row but `--geometry off`, the learned front end's part of that solve (it
  runs where SIFT registers at least MIN_REGISTERED photos but not all: extraction, matching,
  verification, mapping again; `total_s` of cams.json's solver "colmap_learned", read after
  every round): the median and range over the rounds it ran in, ÷ COLMAP (the SIFT pipeline
  on the same photos), in how many rounds it ran, its pairs, seconds a photo (extraction) and
  a pair (matching), the four steps' medians and its share of the solve's median; "did not
  run" where it ran in none.
The package's modules are byte-compiled first, as `pip install` does (an editable install
under PYTHONDONTWRITEBYTECODE, as on the development machine, compiles them at every start:
~0.1 s, and the reference's script imports the package too). Ratios are to COLMAP and to the
torch import of the same round, so machines of different speed
compare; the load average is printed with each round, and each process's peak resident memory
and CPU time (its own, from wait4: the work done, less moved by the shared host's load than
the wall time). Each round's times go to stderr as it ends.
"""

from __future__ import annotations

import argparse
import compileall
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

COLMAP_SCRIPT = """
import sys, tempfile
from pathlib import Path
from relpose_cli.eval.colmap_baseline import run_colmap_mappers
folder = Path(sys.argv[1])
names = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in ('.jpg', '.jpeg', '.png'))
with tempfile.TemporaryDirectory() as tmp:
    reg = run_colmap_mappers(folder, Path(tmp), names, 0, ("incremental",), 1000)["incremental"]
print(f"registered {len(reg)} of {len(names)}")
"""


def _timed(cmd: list[str]) -> tuple[float, str, float, float]:
    """(wall seconds, stdout, peak resident GB, CPU seconds (user + system)) of one run of
    cmd, the last two the process's own, from wait4."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True)
        _, status, usage = os.wait4(proc.pid, 0)
        dt = time.perf_counter() - t
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        if proc.returncode != 0:
            raise SystemExit(f"failed ({proc.returncode}): {' '.join(cmd)}\n{err.read()[-2000:]}")
        return dt, out.read(), usage.ru_maxrss / 2**20, usage.ru_utime + usage.ru_stime


def _image_dir(folder: Path) -> Path:
    return folder / "images" if (folder / "images").is_dir() else folder


def _subset(folder: Path, n: int | None, dst: Path) -> Path:
    """folder itself (n None) or dst with n evenly spaced photos (+ masks, ground truth) linked."""
    if n is None:
        return folder
    src = _image_dir(folder)
    photos = sorted(p for p in src.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    pick = [photos[int(k)] for k in np.linspace(0, len(photos), n, endpoint=False)]
    (dst / "images").mkdir(parents=True)
    for p in pick:
        (dst / "images" / p.name).symlink_to(p.resolve())
        mask = folder / "masks" / f"{p.stem}.png"
        if mask.is_file():
            (dst / "masks").mkdir(exist_ok=True)
            (dst / "masks" / mask.name).symlink_to(mask.resolve())
    for extra in ("cameras_gt.json",):
        if (folder / extra).is_file():
            (dst / extra).symlink_to((folder / extra).resolve())
    return dst


def _front_end(cams: Path) -> dict | None:
    """The learned front end's counts and seconds in a solve's cams.json (solver
    "colmap_learned"), None where it did not run."""
    return (json.loads(cams.read_text()).get("solver") or {}).get("colmap_learned") or None


def _front_end_row(runs: list[dict | None], solve: float) -> tuple[list[float], str]:
    """(total seconds of the rounds it ran in, the result column) of the front end's row."""
    ran = [r for r in runs if r]
    if not ran:
        return [], f"did not run (0 of {len(runs)} rounds)"
    med = {k: statistics.median(r[k] for r in ran)
           for k in ("total_s", "extract_s", "match_s", "verify_s", "map_s", "pairs", "photos")}
    return [r["total_s"] for r in ran], (
        f"ran in {len(ran)} of {len(runs)} rounds; {med['pairs']:.0f} pairs; "
        f"{med['extract_s'] / med['photos']:.3f} s a photo, "
        f"{med['match_s'] / max(med['pairs'], 1):.3f} s a pair; extract / match / verify / "
        f"map {med['extract_s']:.2f} / {med['match_s']:.2f} / {med['verify_s']:.2f} / "
        f"{med['map_s']:.2f} s; {med['total_s'] / solve:.0%} of the solve")


def _accuracy(stdout: str) -> str:
    line = next((s.strip() for s in stdout.splitlines() if "Acc@15" in s), "")
    return line.removeprefix("ground truth: ").removesuffix(" (all ordered pairs)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--n", default=None, help="comma-separated N: evenly spaced subsets")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--modes", default="auto,off", help="--geometry modes of relpose solve")
    args = ap.parse_args()
    extra = ["--weights", args.weights] if args.weights else []
    ns = [int(v) for v in args.n.split(",")] if args.n else [None]
    py = sys.executable
    import relpose_cli

    compileall.compile_dir(Path(relpose_cli.__file__).parent, quiet=1)
    print("| set | N | what | wall s (median) | range s | ÷ COLMAP | ÷ import torch | "
          "CPU s (median) | CPU ÷ COLMAP | peak GB | load | result |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for folder in args.folders:
        for n in ns:
            with tempfile.TemporaryDirectory() as tmp:
                tmp_path = Path(tmp)
                data = _subset(folder, n, tmp_path / "set")
                images = _image_dir(data)
                count = len([p for p in images.iterdir() if p.is_file() or p.is_symlink()])
                rows: dict[str, list[tuple[float, str, float, float]]] = {}
                loads = []
                learned: dict[str, list[dict | None]] = {}  # the front end's stats a round
                for _ in range(args.runs):  # interleaved, so load drifts hit every row alike
                    loads.append(os.getloadavg()[0])
                    rows.setdefault("import torch", []).append(
                        _timed([py, "-c", "import torch"]))
                    rows.setdefault("COLMAP pipeline", []).append(
                        _timed([py, "-c", COLMAP_SCRIPT, str(images)]))
                    for geometry in args.modes.split(","):
                        out = tmp_path / "cams.json"
                        cmd = [py, "-m", "relpose_cli", "solve", str(data), "--out", str(out),
                               "--geometry", geometry, *extra]
                        what = f"relpose solve --geometry {geometry}"
                        rows.setdefault(what, []).append(_timed(cmd))
                        learned.setdefault(what, []).append(_front_end(out))
                    print(f"round {len(loads)} of {args.runs}, load {loads[-1]:.1f}: " + ", ".join(
                        f"{k} {v[-1][0]:.2f} s (CPU {v[-1][3]:.2f})" for k, v in rows.items()),
                        file=sys.stderr, flush=True)  # a long run stopped early keeps its rounds
                med = {k: statistics.median(r[0] for r in v) for k, v in rows.items()}
                cpu = {k: statistics.median(r[3] for r in v) for k, v in rows.items()}
                load = f"{min(loads):.1f}–{max(loads):.1f}"
                for what, runs in rows.items():
                    times = [r[0] for r in runs]
                    peak = max(r[2] for r in runs)
                    last = runs[-1][1]
                    result = (last.strip().splitlines()[-1] if what == "COLMAP pipeline"
                              else _accuracy(last))
                    print(f"| {folder.name} | {count} | {what} | {med[what]:.2f} | "
                          f"{min(times):.2f}–{max(times):.2f} | "
                          f"{med[what] / med['COLMAP pipeline']:.2f} | "
                          f"{med[what] / med['import torch']:.2f} | {cpu[what]:.2f} | "
                          f"{cpu[what] / cpu['COLMAP pipeline']:.2f} | {peak:.2f} | {load} | "
                          f"{result} |",
                          flush=True)
                    if what in learned and not what.endswith(" off"):
                        times, result = _front_end_row(learned[what], med[what])
                        cells = (f"{statistics.median(times):.2f} | "
                                 f"{min(times):.2f}–{max(times):.2f} | "
                                 f"{statistics.median(times) / med['COLMAP pipeline']:.2f}"
                                 if times else "– | – | –")
                        print(f"| {folder.name} | {count} | learned front end in it | {cells} | "
                              f"– | – | – | – | {load} | {result} |", flush=True)


if __name__ == "__main__":
    main()
