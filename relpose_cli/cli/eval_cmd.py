"""`relpose eval`: the paper's rotation-accuracy protocol on CO3D, synthetic renders or folders."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from relpose_cli.cli.common import console, err_console, handle_errors, progress
from relpose_cli.errors import RelposeError
from relpose_cli.eval import evaluate as ev
from relpose_cli.eval import reports
from relpose_cli.eval.datasets import FolderDataset, synthetic_dataset
from relpose_cli.eval.estimators import model_estimator
from relpose_cli.eval.results import merge_results
from relpose_cli.inference.options import SolveOptions
from relpose_cli.io import write_text_atomic

EXIT_CODES = (
    "Exit codes: 0 success; 2 bad input (missing root, unknown category or method, malformed "
    "annotation file, nothing to evaluate, bad shard); 130 interrupted."
)

app = typer.Typer(
    name="eval",
    help="Evaluate rotation accuracy (Acc@15 / Acc@30 over all ordered pairs). " + EXIT_CODES,
    invoke_without_command=True,
    no_args_is_help=False,
    add_completion=False,
)


def _split_list(text: str | None) -> list[str]:
    return [s.strip() for s in (text or "").split(",") if s.strip()]


def _parse_ns(text: str) -> tuple[int, ...]:
    try:
        ns = tuple(int(v) for v in _split_list(text))
    except ValueError:
        raise RelposeError(f"--n must be comma-separated integers, got {text!r}") from None
    if not ns:
        raise RelposeError("--n needs at least one value")
    return ns


def _dist_env() -> tuple[int, int] | None:
    """(rank, world size) under torchrun (RANK / WORLD_SIZE set, world > 1), else None."""
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ:
        world = int(os.environ["WORLD_SIZE"])
        if world > 1:
            return int(os.environ["RANK"]), world
    return None


def _make_dataset(dataset: str, root: Path | None, categories: list[str], split: str,
                  subset: str | None, image_size: int, seed: int, objects: int, views: int,
                  box: str = "whole"):
    if dataset == "co3d":
        from relpose_cli.data.co3d import Co3dDataset

        if root is None:
            raise RelposeError("--dataset co3d needs --root DIR (the CO3D folder)")
        return Co3dDataset(root, categories or None, split=split, subset=subset)
    if dataset == "folder":
        if root is None:
            raise RelposeError("--dataset folder needs --root DIR (a folder with cameras_gt.json)")
        return FolderDataset(root, box=box)
    if dataset == "synthetic":
        return synthetic_dataset(objects, views, image_size, seed, categories or None)
    raise RelposeError(f"unknown dataset {dataset!r}; use co3d, synthetic or folder")


def _print_tables(result: dict[str, Any]) -> None:
    ns, keys, cells = reports.summary_grid(result)
    cfg = result["config"]
    t = Table(title=f"Acc@15 / Acc@30 (%) — {cfg['dataset']}, {cfg['sampling']} sampling")
    t.add_column("method")
    t.add_column("categories")
    for n in ns:
        t.add_column(f"N={n}", justify="right")
    for m, g in keys:
        vals = [cells.get((m, g, n)) for n in ns]
        t.add_row(m, g, *[f"{reports._pct(c['acc15'])} / {reports._pct(c['acc30'])}" if c else "—"
                          for c in vals])
    console.print(t)
    cats = sorted({c["category"] for c in result["per_category"]})
    if len(cats) > 1:
        per = {(c["method"], c["category"], c["n"]): c for c in result["per_category"]}
        pt = Table(title="Per category, Acc@15 / Acc@30 (%)")
        pt.add_column("category")
        cols = [(m, n) for m in cfg["methods"] for n in ns]
        for m, n in cols:
            pt.add_column(f"{m} N={n}", justify="right")
        for cat in cats:
            row = []
            for m, n in cols:
                c = per.get((m, cat, n))
                row.append(f"{reports._pct(c['acc15'])} / {reports._pct(c['acc30'])}" if c else "—")
            pt.add_row(cat, *row)
        console.print(pt)
    skipped = {n: v for n, v in result["skipped_too_short"].items() if v}
    if skipped:
        err_console.print("skipped (fewer than N frames): "
                          + ", ".join(f"N={n}: {v} sequences" for n, v in skipped.items()))


def write_outputs(result: dict[str, Any], out: Path | None, csv: Path | None,
                  markdown: Path | None, plot: Path | None, quiet: bool) -> None:
    """Write every requested file and print the tables (unless quiet)."""
    if out is not None:
        write_text_atomic(out, json.dumps(result, indent=1) + "\n")
    if csv is not None:
        write_text_atomic(csv, reports.csv_report(result))
    if markdown is not None:
        write_text_atomic(markdown, reports.markdown_report(result))
    if plot is not None:
        reports.plot_accuracy(result, plot)
    if not quiet:
        _print_tables(result)


def _load_models(methods: tuple[str, ...], weights: Path | None, regression_weights: Path | None):
    model = regression = None
    if any(m in ev.PIPELINE_METHODS or m.endswith("-faithful") or m in ("novel-view", "hybrid")
           for m in methods):  # geometry-only needs no network
        from relpose_cli.model.weights import load_model

        model = load_model(weights)
    if "regression" in methods:
        from relpose_cli.model.regression import load_regression

        if regression_weights is None:
            raise RelposeError("method regression needs --regression-weights PATH")
        regression = load_regression(regression_weights)
    return model, regression


@app.callback()
@handle_errors
def main(
    ctx: typer.Context,
    dataset: Annotated[str | None, typer.Option(
        help="co3d | synthetic | folder (folder: DIR or its sub-folders with cameras_gt.json).")
    ] = None,
    root: Annotated[Path | None, typer.Option(help="Dataset folder (co3d, folder).")] = None,
    categories: Annotated[str | None, typer.Option(
        help="Comma-separated categories (default: all found).")] = None,
    split: Annotated[str, typer.Option(
        help="CO3D split: test / train (v1 test_known / train_known), a raw key, or all.")
    ] = "test",
    subset: Annotated[str | None, typer.Option(
        help="CO3D v2 set list (set_lists/set_lists_<subset>.json; default fewview_dev).")
    ] = None,
    n: Annotated[str, typer.Option("--n", help="Comma-separated numbers of images N.")
                 ] = "3,5,10,20",
    sampling: Annotated[str, typer.Option(
        help="uniform: floor(linspace(0, n-1, N, endpoint=False)); random: seeded, sorted.")
    ] = "uniform",
    method: Annotated[str, typer.Option(
        help="Comma-separated: " + ", ".join(ev.METHODS) + ".")] = "mst,coordinate-ascent",
    seed: Annotated[int, typer.Option(help="Seed of random sampling and solvers.")] = 0,
    weights: Annotated[Path | None, typer.Option(
        help="RelPose checkpoint (default: the bundled model).")] = None,
    regression_weights: Annotated[Path | None, typer.Option(
        help="Checkpoint of the regression baseline (method regression).")] = None,
    iterations: Annotated[int | None, typer.Option(help="Solver iterations override.")] = None,
    samples: Annotated[int | None, typer.Option(help="Solver samples override.")] = None,
    image_size: Annotated[int | None, typer.Option(
        help="Crop size (default: the model's).")] = None,
    objects: Annotated[int, typer.Option(help="Synthetic: number of held-out objects.")] = 8,
    views: Annotated[int, typer.Option(help="Synthetic: views rendered per object.")] = 20,
    out: Annotated[Path | None, typer.Option(help="Write the full result JSON here.")] = None,
    csv: Annotated[Path | None, typer.Option(help="Write per-sequence rows as CSV.")] = None,
    markdown: Annotated[Path | None, typer.Option(help="Write markdown tables.")] = None,
    plot: Annotated[Path | None, typer.Option(help="Plot accuracy vs N per method (PNG).")
                    ] = None,
    shard: Annotated[str | None, typer.Option(
        help="K/M: evaluate only sequences with index % M == K (K is 0-based); merge the "
             "JSONs with `relpose eval merge`. Under torchrun (`torchrun --nproc_per_node M -- "
             "SCRIPT eval ...`; the `--` stops torchrun reading --n) ranks shard themselves "
             "and rank 0 writes the merged outputs.")] = None,
    box: Annotated[str, typer.Option("--box", help="folder: photo sets without bboxes.json or "
                                     "masks/ get automatic boxes (auto) or the whole image.")
                   ] = "auto",
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress or tables.")] = False,
) -> None:
    """Evaluate rotation accuracy (Acc@15 / Acc@30 of every ordered pair's relative rotation).

    Per sequence, N frames are sampled and each method's rotations are compared pair by pair;
    accuracies are averaged per category, then over categories (seen / unseen as in the paper).
    """
    if ctx.invoked_subcommand is not None:
        return
    if dataset is None:
        raise RelposeError("--dataset is required (co3d, synthetic or folder); see --help")
    methods = tuple(_split_list(method))
    shard_t = ev.parse_shard(shard)
    dist = _dist_env() if shard is None else None
    if dist is not None:
        shard_t = (dist[0], dist[1])
    cfg = ev.EvalConfig(ns=_parse_ns(n), sampling=sampling, methods=methods, seed=seed,
                        shard=shard_t, dataset=dataset,
                        extra={"split": split, "subset": subset, "categories": categories,
                               "iterations": iterations, "samples": samples})
    cfg.check()
    opts = SolveOptions(iterations=iterations, samples=samples).validate()
    from relpose_cli.data.autobox import check_mode

    box = check_mode(box)
    model, regression = _load_models(methods, weights, regression_weights)
    size = image_size or (model.image_size if model is not None else
                          regression.image_size if regression is not None else 224)
    cfg.image_size = size
    if model is not None:
        from relpose_cli.model.weights import model_id

        cfg.extra["model"] = model_id(model)
    data = _make_dataset(dataset, root, _split_list(categories), split, subset, size, seed,
                         objects, views, box)
    estimator = model_estimator(model, regression, opts)
    seqs = ev.shard_sequences(data.sequences(), shard_t)
    with progress(quiet or (dist is not None and dist[0] != 0)) as bar:
        task = bar.add_task("evaluating", total=len(seqs))
        result = ev.run_evaluation(data, estimator, cfg,
                                   on_sequence=lambda _s: bar.advance(task))
    if dist is not None:
        result = _gather(result)
        if result is None:  # not rank 0
            return
    write_outputs(result, out, csv, markdown, plot, quiet)


def _gather(result: dict[str, Any]) -> dict[str, Any] | None:
    """Under torchrun: gather every rank's result on rank 0 (gloo) and merge; None elsewhere."""
    import torch.distributed as tdist

    own = not tdist.is_initialized()
    if own:
        tdist.init_process_group("gloo")
    try:
        parts: list[Any] | None = [None] * tdist.get_world_size() if tdist.get_rank() == 0 else None
        tdist.gather_object(result, parts, dst=0)
        if tdist.get_rank() != 0:
            return None
        return merge_results(list(parts))  # type: ignore[arg-type]
    finally:
        if own:
            tdist.destroy_process_group()


@app.command("merge")
@handle_errors
def merge(
    inputs: Annotated[list[Path], typer.Argument(help="Shard result JSONs (from --out).")],
    out: Annotated[Path, typer.Option(help="Merged result JSON.")],
    csv: Annotated[Path | None, typer.Option(help="Write per-sequence rows as CSV.")] = None,
    markdown: Annotated[Path | None, typer.Option(help="Write markdown tables.")] = None,
    plot: Annotated[Path | None, typer.Option(help="Plot accuracy vs N (PNG).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No tables.")] = False,
) -> None:
    """Merge shard results (`relpose eval --shard K/M --out ...`) into one summary.

    Exit codes: 0 success; 2 unreadable input, different settings, missing or repeated shard.
    """
    results = []
    for p in inputs:
        try:
            results.append(json.loads(Path(p).read_text(encoding="utf-8")))
        except FileNotFoundError:
            raise RelposeError(f"result file not found: {p}") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise RelposeError(f"{p}: not valid JSON ({e})") from None
    write_outputs(merge_results(results), out, csv, markdown, plot, quiet)
