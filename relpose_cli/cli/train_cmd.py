"""`relpose train`: fine-tune the energy model on rendered (or CO3D-format) multi-view data."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Annotated

import typer

from relpose_cli.cli.common import console, handle_errors, progress
from relpose_cli.config import ModelConfig, preset
from relpose_cli.errors import RelposeError


@handle_errors
def command(
    data: Annotated[Path, typer.Argument(help="Render cache folder of .npz shards (see README).")],
    out: Annotated[
        Path, typer.Option("--out", help="Run folder: last.pt, best.pt, log.csv, curve.png.")
    ] = Path("runs/train"),
    val_data: Annotated[
        Path | None, typer.Option("--val-data", help="Render cache of validation objects.")
    ] = None,
    preset_name: Annotated[
        str,
        typer.Option(
            "--preset",
            help="Architecture preset: lite0-synthetic or paper.",
        ),
    ] = "lite0-synthetic",
    steps: Annotated[int, typer.Option(help="Optimiser steps.")] = 20000,
    batch_sequences: Annotated[int, typer.Option(help="Sequences per step.")] = 8,
    views: Annotated[
        int, typer.Option(help="Views per sequence per step; all ordered pairs are used.")
    ] = 5,
    candidates: Annotated[
        int, typer.Option(help="Rotations in the softmax (ground truth + rotated-grid samples).")
    ] = 256,
    candidates_final: Annotated[
        int, typer.Option(help="Rotations in the softmax for the final phase.")
    ] = 2048,
    final_fraction: Annotated[
        float, typer.Option(help="Share of the steps trained with --candidates-final.")
    ] = 0.3,
    shared_negatives: Annotated[
        bool,
        typer.Option(
            help="Draw the softmax's non-ground-truth rotations once per step for all pairs "
            "(2.5x faster at 1024 with the warp term) instead of per pair."
        ),
    ] = True,
    lr: Annotated[
        float, typer.Option(help="AdamW learning rate of the head (backbone tail: x0.1).")
    ] = 3e-4,
    weight_decay: Annotated[float, typer.Option(help="AdamW weight decay.")] = 1e-4,
    trainable_from: Annotated[
        int | None,
        typer.Option(help="First EfficientNet block fine-tuned (earlier ones frozen and cached)."),
    ] = None,
    image_size: Annotated[
        int | None, typer.Option(help="Network input size (default from the preset).")
    ] = None,
    val_every: Annotated[int, typer.Option(help="Validate every N steps.")] = 500,
    val_pairs: Annotated[int, typer.Option(help="Validation pairs per evaluation.")] = 200,
    ckpt_every: Annotated[int, typer.Option(help="Write last.pt every N steps.")] = 250,
    time_limit: Annotated[
        float, typer.Option(help="Stop after this many minutes (0: no limit).")
    ] = 0.0,
    resume: Annotated[
        Path | None,
        typer.Option(help="Resume from a checkpoint written by this command (last.pt)."),
    ] = None,
    init: Annotated[
        Path | None,
        typer.Option(help="Start from these weights (our format) instead of ImageNet; parameters "
                     "the preset adds (e.g. the warp scale) keep their initial values."),
    ] = None,
    max_sequences: Annotated[
        int | None, typer.Option(help="Use at most this many training sequences.")
    ] = None,
    threads: Annotated[int, typer.Option(help="torch CPU threads per process.")] = 2,
    device: Annotated[
        str,
        typer.Option(help="cpu, cuda, cuda:N or auto (CUDA when this machine has it); under "
                     "torchrun each rank takes cuda:LOCAL_RANK."),
    ] = "auto",
    precision: Annotated[
        str,
        typer.Option(help="Of the training forward pass: fp32, bf16 or fp16 (autocast; fp16 "
                     "needs CUDA and scales the loss). Validation is always fp32."),
    ] = "fp32",
    model_kind: Annotated[
        str,
        typer.Option(
            "--model",
            help="relpose (energy model) or regression (the paper's direct-regression baseline).",
        ),
    ] = "relpose",
    tiny: Annotated[
        bool, typer.Option(help="Tiny random model without pretrained weights (smoke tests).")
    ] = False,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Train the RelPose energy model by NLL over SO(3) (runs under torchrun for DDP)."""
    import torch

    from relpose_cli.model.relpose import RelPoseModel
    from relpose_cli.model.weights import init_from
    from relpose_cli.train.curves import plot_learning_curve
    from relpose_cli.train.data import cache_trunk, load_render_cache
    from relpose_cli.train.device import check_precision, resolve_device
    from relpose_cli.train.trainer import TrainConfig, _rank_world, init_distributed, train

    torch.set_num_threads(threads)
    if not data.is_dir():
        raise RelposeError(f"training data folder not found: {data}")
    dev = resolve_device(device)
    check_precision(precision, dev)
    init_distributed(cuda=dev.type == "cuda")
    rank, world = _rank_world()
    if dev.type == "cuda" and world > 1:
        dev = resolve_device(f"cuda:{os.environ.get('LOCAL_RANK', rank)}")
    if dev.index is not None:
        torch.cuda.set_device(dev)
    logging.basicConfig(
        level=logging.INFO if not quiet else logging.WARNING, format="%(asctime)s %(message)s"
    )
    cfg_model: ModelConfig = preset(preset_name)
    if tiny:
        cfg_model = ModelConfig(image_size=32, spatial_channels=8, hidden=32)
    overrides = {
        k: v
        for k, v in {"trainable_from": trainable_from, "image_size": image_size}.items()
        if v is not None
    }
    if overrides:
        cfg_model = ModelConfig(**{**cfg_model.to_dict(), **overrides})
    if model_kind not in ("relpose", "regression"):
        raise RelposeError(f"--model must be relpose or regression, got {model_kind!r}")
    if model_kind == "regression":
        from relpose_cli.model.regression import RegressionConfig, build_regression_model

        model = build_regression_model(
            RegressionConfig(
                image_size=cfg_model.image_size, trainable_from=cfg_model.trainable_from
            ),
            pretrained_backbone=not tiny,
        )
    else:
        model = RelPoseModel(cfg_model, pretrained_backbone=not tiny and init is None)
        if init is not None:
            fresh = init_from(model, init)
            if fresh and rank == 0:
                console.print(f"--init: new in this architecture: {', '.join(fresh)}")
    bank = load_render_cache(data, max_sequences)
    if world > 1:  # each rank trains on its own slice of the sequences
        bank = bank.subset(range(rank, bank.num_sequences, world))
    val = load_render_cache(val_data) if val_data else None
    cfg = TrainConfig(
        steps=steps,
        batch_sequences=batch_sequences,
        views=views,
        candidates=candidates,
        candidates_final=candidates_final,
        final_fraction=final_fraction,
        shared_negatives=shared_negatives,
        lr=lr,
        weight_decay=weight_decay,
        val_every=val_every,
        val_pairs=val_pairs,
        ckpt_every=ckpt_every,
        time_limit_min=time_limit,
        seed=seed,
        device=str(dev),
        precision=precision,
    )
    meta = {
        "training_data": str(data),
        "sequences": bank.num_sequences * world,
        "images": len(bank.images) * world,
        "preset": preset_name,
    }
    on = None if dev.type == "cpu" else dev
    model.to(dev)
    with progress(quiet or rank != 0) as bar:
        cache_trunk(bank, model.backbone.trunk, model.image_size, progress=bar, device=on,
                    batch=64 if on is None else 512)
        if val is not None:
            cache_trunk(val, model.backbone.trunk, model.image_size, progress=bar, device=on,
                        batch=64 if on is None else 512)
        last = train(model, bank, val, out, cfg, resume=resume, meta=meta, progress=bar)
    if rank == 0:
        plot_learning_curve(out / "log.csv", out / "curve.png")
        console.print(f"wrote {last} and {out / 'curve.png'}")
