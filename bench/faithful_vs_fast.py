"""Bench: the fast coordinate ascent against the paper's (faithful) one, on a CPU budget.

The paper's solver (200 steps, each a random camera scored on 250,000 uniform samples) costs
about an hour per N = 3 solve here, so this runs it with fewer samples (`--samples`, default
5,000) and says so. Both solvers see the same held-out rendered sequences (`relpose eval
--dataset synthetic`: test objects of training categories and objects of held-out categories),
the same frames (`--sampling`) and the same network. Per (sequence, N) it stores the Acc@15 /
Acc@30 over all ordered pairs of both, and prints the mean of each, the paired difference
(fast - faithful) with its standard error, and the time per solve; the full faithful time is
extrapolated as the faithful table's time plus 200 times the seconds of one step at 250,000
samples, both measured once per N on the first sequence's frames (shard 0).

Rows are appended to `--rows` as they finish, so an interrupted run resumes where it stopped and
two processes can share the work (`--shard 0/2`, `--shard 1/2`, same `--rows` file names with
the shard suffix); `--report` prints the table from the rows files alone.

    nice -n 15 python bench/faithful_vs_fast.py --objects 15 --ns 3,5 --shard 0/2 &
    nice -n 15 python bench/faithful_vs_fast.py --objects 15 --ns 3,5 --shard 1/2 &
    python bench/faithful_vs_fast.py --report cache/faithful/rows_*.jsonl
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from relpose_cli.data.images import to_tensor
from relpose_cli.data.sampling import uniform_indices
from relpose_cli.eval import datasets, estimators
from relpose_cli.eval import evaluate as ev
from relpose_cli.inference.options import SolveOptions
from relpose_cli.inference.pipeline import build_scorer
from relpose_cli.inference.solvers import coordinate_ascent, mst
from relpose_cli.inference.solvers.coordinate_ascent import FAITHFUL_ITERATIONS, FAITHFUL_SAMPLES
from relpose_cli.model.weights import load_model

FAST, FAITHFUL = "coordinate-ascent", "coordinate-ascent-faithful"
TIMING = "full-step-timing"


def run(args: argparse.Namespace) -> None:
    """Evaluate this shard's sequences not yet in the rows file, appending one line per row."""
    torch.set_num_threads(args.threads)
    rows_path = Path(args.rows)
    rows_path.parent.mkdir(parents=True, exist_ok=True)
    done = {(r["sequence"], r["n"], r["method"]) for r in read_rows([rows_path])}
    model = load_model(args.weights)
    dataset = datasets.synthetic_dataset(args.objects, args.views, model.config.image_size,
                                         args.seed)
    shard = ev.parse_shard(args.shard)
    methods = {FAST: estimators.model_estimator(model),
               FAITHFUL: estimators.model_estimator(model, opts=SolveOptions(samples=args.samples))}
    seqs = ev.shard_sequences(dataset.sequences(), shard)
    if shard[0] == 0 and seqs:
        for n in args.ns:
            if (seqs[0].name, n, TIMING) not in done:
                append(rows_path, [time_full_step(model, dataset, seqs[0], n, args.seed)])
    for seq in seqs:
        for n in args.ns:
            for method, estimate in methods.items():
                if (seq.name, n, method) in done:
                    continue
                cfg = ev.EvalConfig(ns=(n,), sampling=args.sampling, methods=(method,),
                                    seed=args.seed, image_size=model.config.image_size,
                                    dataset="synthetic")
                rows, _ = ev.evaluate_sequence(dataset, seq, estimate, cfg)
                for r in rows:
                    r["samples"] = args.samples if method == FAITHFUL else 0
                append(rows_path, rows)
                print(f"{seq.category}/{seq.name} N={n} {method}: "
                      f"{rows[0]['acc30']:.2f} in {rows[0]['seconds']:.1f} s", flush=True)


def time_full_step(model, dataset, seq, n: int, seed: int) -> dict:
    """Seconds of the faithful table and of one faithful step at the paper's 250,000 samples."""
    crops = dataset.load_crops(seq, uniform_indices(len(seq), n),
                               model.config.image_size)
    images = to_tensor(list(crops))
    with torch.no_grad():
        start = time.perf_counter()
        scorer = build_scorer(model, images, SolveOptions(faithful=True))
        table = time.perf_counter() - start
        init = mst(scorer).rotations
        start = time.perf_counter()
        coordinate_ascent(scorer, init, torch.Generator().manual_seed(seed), faithful=True,
                          iterations=2, samples=FAITHFUL_SAMPLES)
        step = (time.perf_counter() - start) / 2
    return {"sequence": seq.name, "n": n, "method": TIMING, "table_seconds": table,
            "step_seconds": step, "samples": FAITHFUL_SAMPLES}


def append(path: Path, rows: list[dict]) -> None:
    with open(path, "a") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")


def read_rows(paths: list[Path]) -> list[dict]:
    rows = []
    for p in paths:
        if p.is_file():
            rows += [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    return rows


def report(rows: list[dict]) -> None:
    """Markdown table: per N, means of both solvers, paired difference ± standard error, time."""
    by = {(r["sequence"], r["n"], r["method"]): r for r in rows if r["method"] != TIMING}
    samples = {r["samples"] for r in rows if r["method"] == FAITHFUL}
    print(f"faithful samples per step: {sorted(samples)}; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores\n")
    print("| N | sequences | metric | fast | faithful (reduced) | fast - faithful (± s.e.) |")
    print("|---|---|---|---|---|---|")
    timing = []
    for n in sorted({k[1] for k in by}):
        seqs = sorted(s for s, m, meth in by if m == n and meth == FAST
                      and (s, n, FAITHFUL) in by)
        if not seqs:
            continue
        for metric in ("acc15", "acc30"):
            a = np.array([by[(s, n, FAST)][metric] for s in seqs])
            b = np.array([by[(s, n, FAITHFUL)][metric] for s in seqs])
            d = a - b
            se = d.std(ddof=1) / math.sqrt(len(d)) if len(d) > 1 else float("nan")
            print(f"| {n} | {len(seqs)} | {metric} | {a.mean():.3f} | {b.mean():.3f} | "
                  f"{d.mean():+.3f} ± {se:.3f} |")
        t_fast = np.mean([by[(s, n, FAST)]["seconds"] for s in seqs])
        t_faith = np.mean([by[(s, n, FAITHFUL)]["seconds"] for s in seqs])
        full = [r["table_seconds"] + FAITHFUL_ITERATIONS * r["step_seconds"]
                for r in rows if r["method"] == TIMING and r["n"] == n]
        timing.append((n, t_fast, t_faith, full[0] if full else float("nan")))
    print("\n| N | fast s/solve | faithful (reduced) s/solve | faithful 250,000 (extrapolated) |")
    print("|---|---|---|---|")
    for n, t_fast, t_faith, full in timing:
        print(f"| {n} | {t_fast:.2f} | {t_faith:.1f} | {full:,.0f} s "
              f"({FAITHFUL_ITERATIONS} steps) |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="checkpoint (default: the bundled model)")
    ap.add_argument("--objects", type=int, default=15,
                    help="held-out objects per group (seen / unseen categories): 2x sequences")
    ap.add_argument("--views", type=int, default=20)
    ap.add_argument("--ns", default="3,5")
    ap.add_argument("--sampling", default="random", choices=("random", "uniform"))
    ap.add_argument("--samples", type=int, default=5000, help="faithful samples per step")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--shard", default="0/1")
    ap.add_argument("--rows", default=None, help="rows file (default cache/faithful/rows_K.jsonl)")
    ap.add_argument("--report", nargs="*", default=None, help="print the table from rows files")
    args = ap.parse_args()
    if args.report is not None:
        report(read_rows([Path(p) for p in args.report]))
        return
    args.ns = [int(v) for v in args.ns.split(",")]
    if args.rows is None:
        args.rows = f"cache/faithful/rows_{args.shard.split('/')[0]}.jsonl"
    start = time.perf_counter()
    run(args)
    print(f"done in {time.perf_counter() - start:.0f} s")
    report(read_rows([Path(args.rows)]))


if __name__ == "__main__":
    main()
