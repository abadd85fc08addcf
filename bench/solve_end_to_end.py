"""Wall time and peak memory of the whole `relpose solve` command (process start, model load,
images -> cams.json) on photo folders, with two-view geometry on and off.

    python bench/solve_end_to_end.py FOLDER [FOLDER ...] [--runs 3] [--weights PATH]

The folders of RESULTS.md are made by bench/make_turntable.py (20 views of validation mesh 0,
and every 4th of them for N = 5).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run_once(folder: Path, geometry: str, extra: list[str]) -> tuple[float, float, str]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cams.json"
        cmd = [
            sys.executable,
            "-m",
            "relpose_cli",
            "solve",
            str(folder),
            "--out",
            str(out),
            "--geometry",
            geometry,
            *extra,
        ]
        t = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        dt = time.perf_counter() - t
        acc = next((line.strip() for line in res.stdout.splitlines() if "Acc@15" in line), "")
        json.loads(out.read_text())
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return dt, peak_mb, acc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--weights", default=None)
    args = ap.parse_args()
    extra = ["--weights", args.weights] if args.weights else []
    print("| folder | images | geometry | wall s (median) | range s | peak MB | accuracy |")
    print("|---|---|---|---|---|---|---|")
    for folder in args.folders:
        n = len(list((folder / "images").glob("*"))) if (folder / "images").is_dir() else "?"
        for geometry in ("off", "auto"):
            runs = [run_once(folder, geometry, extra) for _ in range(args.runs)]
            wall = statistics.median(r[0] for r in runs)
            peak = max(r[1] for r in runs)
            lo, hi = min(r[0] for r in runs), max(r[0] for r in runs)
            print(f"| {folder.name} | {n} | {geometry} | {wall:.2f} | {lo:.2f}–{hi:.2f} "
                  f"| {peak:.0f} | {runs[-1][2]} |")


if __name__ == "__main__":
    main()
