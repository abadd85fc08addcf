"""Measure a checkpoint for MODEL_CARD.md: held-out pairwise accuracy, prior, multimodality, plots.

    python bench/model_card.py --weights relpose_cli/weights/relpose-lite0-synthetic.pt \
        --train cache/train --test cache/test --test-categories cache/test_categories \
        --pairs 300 --out docs/model_card

Pairwise top-1 = argmax of the energy over the 36,864-rotation HEALPix grid, error against the
ground-truth R_j_from_i, over random view pairs of random held-out sequences. The "prior" row is
the best image-independent answer: the single rotation nearest most training relative rotations.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import by_baseline  # noqa: E402

from relpose_cli.geometry.rotations import geodesic_distance  # noqa: E402
from relpose_cli.geometry.so3_grid import healpix_grid  # noqa: E402
from relpose_cli.inference.distribution import count_separated_modes, pair_distribution  # noqa: E402
from relpose_cli.model.weights import load_model  # noqa: E402
from relpose_cli.train.data import SequenceBank, cache_trunk, load_render_cache  # noqa: E402
from relpose_cli.train.trainer import evaluate_pairs  # noqa: E402


def band_sequences(bank: SequenceBank) -> list[int]:
    """Sequences whose cameras all sit in the turntable band (elevation -12°..52° above +Z)."""
    out = []
    for s in range(bank.num_sequences):
        R = bank.R[bank.views_of(s)].double()
        forward = R[:, 2, :]  # optical axis in world coordinates (rows of R_cam_from_world)
        elevation = torch.rad2deg(torch.asin((-forward[:, 2]).clamp(-1, 1)))
        if bool(((elevation > -12) & (elevation < 52)).all()):
            out.append(s)
    return out


def prior_rotation(train: SequenceBank, grid: torch.Tensor, n: int = 20000) -> torch.Tensor:
    """The grid rotation within 15° of the most training relative rotations."""
    rel = torch.stack([train.R[b] @ train.R[a].T for a, b in train.random_pairs(n, 0)])
    cos = (grid.reshape(-1, 9) @ rel.reshape(-1, 9).T - 1) / 2  # cos of angle, (G, n)
    counts = (cos > math.cos(math.radians(15))).sum(1)
    return grid[counts.argmax()]


def prior_accuracy(bank: SequenceBank, R_prior: torch.Tensor, n: int) -> dict:
    errs = torch.tensor(
        [
            math.degrees(float(geodesic_distance(R_prior, bank.R[b] @ bank.R[a].T)))
            for a, b in bank.random_pairs(n, 1)
        ]
    )
    return {
        "acc15": float((errs < 15).float().mean()),
        "acc30": float((errs < 30).float().mean()),
        "median_err": float(errs.median()),
    }


@torch.no_grad()
def multimodal_share(model, bank: SequenceBank, grid, n: int, symmetric: bool) -> tuple[float, int]:
    """Share of pairs whose distribution has >= 2 modes of >= 10% mass at least 45° apart."""
    seqs = [s for s in range(bank.num_sequences) if bool(bank.symmetric[s]) == symmetric]
    if not seqs:
        return float("nan"), 0
    sub = bank.subset(seqs)
    pairs = sub.random_pairs(n, 2)
    feats = model.features_from_map(model.backbone.tail(sub.trunk.float()))
    multi = sum(
        count_separated_modes(pair_distribution(model, feats[a], feats[b], grid)) >= 2
        for a, b in pairs
    )
    return multi / len(pairs), len(pairs)


def real_photo_plots(model, sets: list[Path], out: Path) -> list[Path]:
    """Pairwise plots for two pairs of each real photo set (crops from its boxes or masks)."""
    from relpose_cli.data.folder import load_crops, load_photo_set
    from relpose_cli.data.images import to_tensor
    from relpose_cli.export.distribution_plot import plot_distribution
    from relpose_cli.geometry.so3_grid import uniform_samples

    written = []
    rots = uniform_samples(50000, torch.Generator().manual_seed(0))
    for folder in sets:
        photos = load_photo_set(folder)
        crops = load_crops(photos, model.image_size)
        with torch.no_grad():
            feats = model.encode(to_tensor([c.image for c in crops]))
        n = len(crops)
        for a, b in ((0, 1), (0, n // 2)):
            dist = pair_distribution(model, feats[a], feats[b], rots)
            path = out / f"real_{folder.name}_{a}_{b}.png"
            plot_distribution(
                rots,
                dist.probs,
                path,
                images=(crops[a].image, crops[b].image),
                title=f"{folder.name}: {crops[a].name} → {crops[b].name}",
            )
            written.append(path)
    return written


@torch.no_grad()
def synthetic_plots(model, bank: SequenceBank, out: Path, grid) -> list[Path]:
    """Pairwise plots with ground truth for one symmetric and one asymmetric held-out sequence."""
    from relpose_cli.export.distribution_plot import plot_distribution

    written = []
    for symmetric in (True, False):
        seqs = [s for s in range(bank.num_sequences) if bool(bank.symmetric[s]) == symmetric]
        if not seqs:
            continue
        views = bank.views_of(seqs[0])
        a, b = int(views[0]), int(views[2])
        feats = model.features_from_map(model.backbone.tail(bank.trunk[[a, b]].float()))
        dist = pair_distribution(model, feats[0], feats[1], grid)
        kind = "symmetric" if symmetric else "asymmetric"
        path = out / f"synthetic_{kind}.png"
        plot_distribution(
            grid,
            dist.probs,
            path,
            gt=bank.R[b] @ bank.R[a].T,
            images=(bank.images[a].numpy(), bank.images[b].numpy()),
            title=f"held-out {bank.categories[seqs[0]]} ({kind})",
        )
        written.append(path)
    return written


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", required=True)
    ap.add_argument("--train", default="cache/train")
    ap.add_argument("--test", default="cache/test")
    ap.add_argument("--test-categories", default="cache/test_categories")
    ap.add_argument("--pairs", type=int, default=300)
    ap.add_argument("--out", default="docs/model_card")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--photos", nargs="*", default=[], help="real photo set folders to plot")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = load_model(args.weights)
    grid = healpix_grid(3)
    train = load_render_cache(args.train, max_sequences=800)
    R_prior = prior_rotation(train, healpix_grid(2))
    results = {}
    for name, folder in (
        ("held-out objects", args.test),
        ("held-out categories", args.test_categories),
    ):
        bank = load_render_cache(folder)
        cache_trunk(bank, model.backbone.trunk, model.image_size)
        band = band_sequences(bank)
        sphere = [s for s in range(bank.num_sequences) if s not in set(band)]
        every = evaluate_pairs(model, bank, args.pairs, grid, seed=5, per_pair=True)
        rows = {"all": {k: v for k, v in every.items() if k not in ("errors", "baselines")}}
        rows.update(by_baseline(every["errors"], every["baselines"]))
        if band:
            rows["band"] = evaluate_pairs(model, bank.subset(band), args.pairs, grid, seed=6)
        if sphere:
            rows["sphere"] = evaluate_pairs(
                model, bank.subset(sphere), max(50, args.pairs // 3), grid, seed=7
            )
        rows["prior (all)"] = prior_accuracy(bank, R_prior, args.pairs)
        if band:
            rows["prior (band)"] = prior_accuracy(bank.subset(band), R_prior, args.pairs)
        sym, n_sym = multimodal_share(model, bank, grid, 60, symmetric=True)
        asym, n_asym = multimodal_share(model, bank, grid, 60, symmetric=False)
        rows["multimodal share"] = {
            "symmetric": sym,
            "symmetric_pairs": n_sym,
            "asymmetric": asym,
            "asymmetric_pairs": n_asym,
        }
        results[name] = rows
        if name == "held-out objects":
            synthetic_plots(model, bank, out, grid)
        print(f"## {name} ({bank.num_sequences} sequences, {len(band)} band)")
        print("| subset | Acc@15 | Acc@30 | median error (°) |")
        print("|---|---|---|---|")
        for key, r in rows.items():
            if "acc15" in r:
                print(f"| {key} | {r['acc15']:.3f} | {r['acc30']:.3f} | {r['median_err']:.1f} |")
        print(
            f"\nmultimodal (≥2 modes ≥10% mass, ≥45° apart): symmetric objects {sym:.2f} of "
            f"{n_sym} pairs, asymmetric {asym:.2f} of {n_asym}\n"
        )
    (out / "metrics.json").write_text(json.dumps(results, indent=2))
    real_photo_plots(model, [Path(p) for p in args.photos], out)


if __name__ == "__main__":
    main()
