"""Learning-curve PNG from a training log.csv (matplotlib, Agg)."""

from __future__ import annotations

import csv
from pathlib import Path

from relpose_cli.io import atomic_path


def plot_learning_curve(log_csv: str | Path, out_png: str | Path) -> Path:
    """Loss (left) and validation Acc@15/Acc@30 (right) against training step.

    The left panel shows the NLL column where the log has one (logs of runs with the removed
    auxiliary losses added them to "loss"); older logs' "loss" is the NLL itself.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(open(log_csv)))
    key = "nll" if any(r.get("nll") for r in rows) else "loss"
    steps = [int(r["step"]) for r in rows if r.get(key)]
    loss = [float(r[key]) for r in rows if r.get(key)]
    val = [r for r in rows if r.get("val_acc30")]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    a.plot(steps, loss)
    a.set_xlabel("step")
    a.set_ylabel("NLL (sampled softmax, EMA)")
    a.set_title("training loss")
    if val:
        vs = [int(r["step"]) for r in val]
        b.plot(vs, [float(r["val_acc15"]) for r in val], "o-", label="Acc@15")
        b.plot(vs, [float(r["val_acc30"]) for r in val], "o-", label="Acc@30")
        b.legend()
    b.set_xlabel("step")
    b.set_ylabel("held-out pairwise top-1 accuracy")
    b.set_ylim(0, 1)
    b.set_title("validation (val objects)")
    fig.tight_layout()
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return Path(out_png)
