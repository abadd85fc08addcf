"""Reports of an evaluation result: markdown tables, per-sequence CSV, accuracy-vs-N plot."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


def _pct(v: float) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:.1f}"


def summary_grid(result: dict[str, Any]) -> tuple[list[int], list[tuple[str, str]],
                                                   dict[tuple[str, str, int], dict]]:
    """(Ns, [(method, group)] rows, {(method, group, N): summary entry}) for table layouts."""
    cells = {(s["method"], s["group"], s["n"]): s for s in result["summary"]}
    ns = sorted({s["n"] for s in result["summary"]})
    order = {m: k for k, m in enumerate(result["config"]["methods"])}
    gorder = {"seen": 0, "unseen": 1, "other": 2, "all": 3}
    keys = sorted({(m, g) for m, g, _ in cells}, key=lambda x: (order.get(x[0], 99),
                                                                 gorder.get(x[1], 9)))
    # "all" equals the single group when only one group is present: drop the duplicate.
    groups = {g for _, g in keys if g != "all"}
    if len(groups) == 1:
        keys = [k for k in keys if k[1] != "all"]
    return ns, keys, cells


def markdown_report(result: dict[str, Any]) -> str:
    """Summary (method × group rows, N columns of Acc@15 / Acc@30 in %) and per-category tables."""
    ns, keys, cells = summary_grid(result)
    cfg = result["config"]
    lines = [f"### Rotation accuracy ({cfg['dataset']}, {cfg['sampling']} sampling), "
             "Acc@15 / Acc@30 (%)", ""]
    lines.append("| method | categories | " + " | ".join(f"N={n}" for n in ns) + " |")
    lines.append("|---|---|" + "---|" * len(ns))
    for m, g in keys:
        vals = [cells.get((m, g, n)) for n in ns]
        txt = [f"{_pct(c['acc15'])} / {_pct(c['acc30'])}" if c else "—" for c in vals]
        lines.append(f"| {m} | {g} | " + " | ".join(txt) + " |")
    lines += ["", "### Per category, Acc@15 / Acc@30 (%)", ""]
    methods = cfg["methods"]
    per = {(c["method"], c["category"], c["n"]): c for c in result["per_category"]}
    cats = sorted({c["category"] for c in result["per_category"]})
    cols = [(m, n) for m in methods for n in ns]
    lines.append("| category | " + " | ".join(f"{m} N={n}" for m, n in cols) + " |")
    lines.append("|---|" + "---|" * len(cols))
    for cat in cats:
        txt = []
        for m, n in cols:
            c = per.get((m, cat, n))
            txt.append(f"{_pct(c['acc15'])} / {_pct(c['acc30'])}" if c else "—")
        lines.append(f"| {cat} | " + " | ".join(txt) + " |")
    skipped = {n: v for n, v in result["skipped_too_short"].items() if v}
    if skipped:
        lines += ["", "Skipped (fewer than N frames): "
                  + ", ".join(f"N={n}: {v}" for n, v in skipped.items())]
    return "\n".join(lines) + "\n"


CSV_FIELDS = ("dataset", "category", "group", "sequence", "method", "n", "sampling", "acc15",
              "acc30", "auc30", "mean_error", "median_error", "seconds", "frames")


def csv_report(result: dict[str, Any]) -> str:
    """Per-sequence rows as CSV (frames joined with spaces)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in result["rows"]:
        w.writerow({**r, "frames": " ".join(map(str, r["frames"]))})
    return buf.getvalue()


def plot_accuracy(result: dict[str, Any], path: str | Path) -> Path:
    """Accuracy vs N per method (Acc@15 and Acc@30 panels; seen solid, unseen dashed) -> PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from relpose_cli.io import atomic_path

    ns, keys, cells = summary_grid(result)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    styles = {"seen": "-", "unseen": "--", "other": "-", "all": ":"}
    for ax, metric, title in zip(axes, ("acc15", "acc30"), ("Acc@15", "Acc@30"), strict=True):
        for k, (m, g) in enumerate(keys):
            xs = [n for n in ns if (m, g, n) in cells]
            ys = [100 * cells[(m, g, n)][metric] for n in xs]
            ax.plot(xs, ys, styles.get(g, "-"), marker="o", color=f"C{k % 10}",
                    label=f"{m} ({g})")
        ax.set_xticks(ns)
        ax.set_xlabel("N (images)")
        ax.set_title(title)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("accuracy (%)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return path
