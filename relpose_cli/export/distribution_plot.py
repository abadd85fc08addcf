"""The paper's picture of P(R | I1, I2): Mollweide projection of yaw/pitch, roll as colour."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from relpose_cli.geometry.rotations import euler_yaw_pitch_roll
from relpose_cli.io import atomic_path


def plot_distribution(
    rotations: torch.Tensor,
    probs: torch.Tensor,
    out_png: str | Path,
    gt: torch.Tensor | None = None,
    title: str = "",
    images: tuple[np.ndarray, np.ndarray] | None = None,
    max_points: int = 4000,
) -> Path:
    """Scatter the most probable rotations (marker size ∝ probability) on a Mollweide map.

    Position: yaw (longitude) and pitch (latitude) of R = Ry(yaw) Rx(pitch) Rz(roll); colour: roll
    on a cyclic colour wheel (inset). `gt` (3, 3) is drawn as an open circle.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keep = probs.argsort(descending=True)[:max_points]
    ypr = euler_yaw_pitch_roll(rotations[keep].double()).numpy()
    p = probs[keep].double().numpy()
    cmap = plt.get_cmap("hsv")
    ncols = 3 if images is not None else 1
    fig = plt.figure(figsize=(4 * ncols + 4, 4.2))
    if images is not None:
        for k, im in enumerate(images):
            ax_im = fig.add_axes([0.01 + 0.16 * k, 0.25, 0.15, 0.5])
            ax_im.imshow(im)
            ax_im.set_title(f"image {k + 1}", fontsize=9)
            ax_im.axis("off")
        left = 0.34
    else:
        left = 0.05
    ax = fig.add_axes([left, 0.08, 0.98 - left - 0.12, 0.84], projection="mollweide")
    sizes = 2000.0 * p / max(p.max(), 1e-12) * max(0.05, min(1.0, p.max() * 50))
    ax.scatter(
        ypr[:, 0],
        ypr[:, 1],
        s=np.maximum(sizes, 0.5),
        c=cmap((ypr[:, 2] + math.pi) / (2 * math.pi)),
        alpha=0.8,
        linewidths=0,
    )
    if gt is not None:
        g = euler_yaw_pitch_roll(gt.double()[None])[0].numpy()
        ax.scatter(
            [g[0]],
            [g[1]],
            s=500,
            facecolors="none",
            edgecolors=[cmap((g[2] + math.pi) / (2 * math.pi))],
            linewidths=2.5,
        )
        ax.scatter([g[0]], [g[1]], s=560, facecolors="none", edgecolors="black", linewidths=0.8)
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("yaw")
    ax.set_ylabel("pitch")
    ax.set_title(title or "P(R_2_from_1 | I1, I2)", fontsize=10)
    wheel = fig.add_axes([0.88, 0.05, 0.1, 0.2], projection="polar")
    theta = np.linspace(0, 2 * np.pi, 128)
    wheel.scatter(theta, np.ones_like(theta), c=cmap(theta / (2 * np.pi)), s=20)
    wheel.set_yticks([])
    wheel.set_xticks([0, np.pi / 2, np.pi, 3 * np.pi / 2])
    wheel.set_xticklabels(["180°", "270°", "0°", "90°"], fontsize=6)
    wheel.set_title("roll", fontsize=8)
    with atomic_path(out_png) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return Path(out_png)
