"""Training loop: fine-tune the backbone's tail and the energy head by NLL over SO(3) grids.

CPU efficiency comes from three things, each measured (see MODEL_CARD.md): the frozen trunk's
activations are computed once per image (`cache_trunk`); every step uses all ordered pairs of
several views of a few sequences, so each image feature serves V-1 pairs; and the softmax runs
over a random subset of the rigidly rotated equivolumetric grid, growing as training proceeds.
On a GPU (`TrainConfig.device`) the same loop runs with the forward pass in mixed precision.
Runs under `torchrun` (DDP, gloo on CPU / nccl on GPU) when the process group env is set.
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch import Tensor, nn

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.rotations import geodesic_distance, rotation_angle
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.log import logger
from relpose_cli.model.regression import RegressionModel, regression_loss, save_regression
from relpose_cli.model.relpose import RelPoseModel
from relpose_cli.model.weights import read_checkpoint, save_checkpoint
from relpose_cli.train.data import SequenceBank, to_network_input
from relpose_cli.train.device import autocast, check_precision, grad_scaler
from relpose_cli.train.loss import candidate_rotations, nll_loss, shared_negatives


@dataclass
class TrainConfig:
    steps: int = 20000
    batch_sequences: int = 8
    views: int = 5
    candidates: int = 256
    candidates_final: int = 2048
    final_fraction: float = 0.3  # last share of the steps uses `candidates_final`
    shared_negatives: bool = True  # one uniform negative set per step (loss.shared_negatives)
    lr: float = 3e-4
    backbone_lr_scale: float = 0.1
    weight_decay: float = 1e-4
    warmup: int = 200
    val_every: int = 500
    val_pairs: int = 200
    ckpt_every: int = 250
    time_limit_min: float = 0.0  # 0 = no limit
    seed: int = 0
    device: str = "cpu"  # a torch device name: cpu, cuda, cuda:N
    precision: str = "fp32"  # of the forward pass: fp32, bf16 or fp16 (train/device.py)


MAX_BAD_STEPS = 100  # non-finite losses in a row that end a run as diverged


class TrainStep(nn.Module):
    """One loss evaluation as a module, so DDP can wrap it.

    RelPose models get the NLL over candidate rotations; the regression baseline
    (`--model regression`) the geodesic error of its predicted R_j_from_i. For RelPose models
    `parts` keeps the last step's NLL for the log.
    """

    def __init__(
        self,
        model: RelPoseModel | RegressionModel,
        shared_negatives: bool = False,
    ) -> None:
        super().__init__()
        self.model = model
        self.shared_negatives = shared_negatives
        self.parts: dict[str, float] = {}

    def forward(
        self,
        trunk_acts: Tensor,
        R: Tensor,
        seq_views: int,
        candidates: int,
        grid: Tensor,
        generator: torch.Generator,
    ) -> tuple[Tensor, Tensor]:
        m = self.model
        feats = m.features_from_map(m.backbone.tail(trunk_acts.float()))  # (B·V, D)
        B = feats.shape[0] // seq_views
        idx = torch.arange(B * seq_views).view(B, seq_views)
        ii, jj = torch.meshgrid(torch.arange(seq_views), torch.arange(seq_views), indexing="ij")
        off = ii != jj
        gi = idx[:, ii[off]].reshape(-1)
        gj = idx[:, jj[off]].reshape(-1)
        shared = self.shared_negatives and candidates < grid.shape[0]
        # Rotations stay fp32 under autocast: the positional encoding multiplies them by up to
        # 2^7, and `warp_matrix` scatters in their dtype. Only the network runs in bf16/fp16.
        with torch.autocast(feats.device.type, enabled=False):
            R_rel = R[gj] @ R[gi].transpose(-1, -2)  # R_j_from_i
            if shared and not isinstance(m, RegressionModel):
                negatives = shared_negatives(grid, candidates - 1, generator)
                negative_query = m.query_embedding(negatives)  # its warp weights too
            elif not isinstance(m, RegressionModel):
                cands = candidate_rotations(R_rel, grid, candidates, generator)
        if isinstance(m, RegressionModel):
            pred = m.predict(feats[gi], feats[gj])
            return regression_loss(pred.float(), R_rel), pred.detach()
        if shared:  # = pair_energies(pair, negatives) for the negatives
            pair = m.pair_embedding(feats[gi], feats[gj])
            energies = torch.cat(
                [
                    m.pair_energies(pair, R_rel[:, None]),
                    m.score(pair, negative_query),
                ],
                -1,
            )
        else:
            energies = m.energies(feats[gi], feats[gj], cands)
        loss = nll_loss(energies)
        self.parts = {"nll": float(loss.detach())}
        return loss, energies.detach()


def _rank_world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed(cuda: bool | None = None) -> bool:
    """Join the torchrun process group when its environment is set (gloo on CPU, nccl on GPU).

    cuda: whether the ranks train on CUDA devices (default: whether this machine has one)."""
    if cuda is None:
        cuda = torch.cuda.is_available()
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ and not dist.is_initialized():
        backend = "nccl" if cuda else "gloo"
        dist.init_process_group(backend)
        return True
    return False


@torch.no_grad()
def evaluate_pairs(
    model: RelPoseModel,
    bank: SequenceBank,
    n_pairs: int,
    grid: Tensor,
    seed: int = 0,
    per_pair: bool = False,
) -> dict:
    """Top-1 accuracy of pairwise argmax over `grid` on random view pairs of `bank`.

    per_pair adds each pair's error and ground-truth rotation angle (the baseline), in degrees.
    The network runs on the model's device, in fp32; on a GPU pairs are scored 16 at a time
    (on the CPU one at a time, as always, so CPU numbers stay bit for bit those of before).
    """
    model.eval()
    device = next(model.parameters()).device
    grid = grid.cpu()
    pairs = bank.random_pairs(n_pairs, seed)
    ids = torch.tensor(sorted({v for p in pairs for v in p}))
    where = {int(v): k for k, v in enumerate(ids)}
    if bank.trunk is not None:
        trunk = bank.trunk[ids.to(bank.trunk.device)].to(device)
        feats = model.features_from_map(model.backbone.tail(trunk.float()))
    else:
        feats = model.encode(to_network_input(bank.images[ids], model.image_size).to(device))
    regression = isinstance(model, RegressionModel)
    q = None if regression else model.query_embedding(grid.to(device))
    chunk = 1 if device.type == "cpu" else 16
    errs, nll, baselines = [], [], []
    for start in range(0, len(pairs), chunk):
        batch = pairs[start : start + chunk]
        fa = feats[[where[a] for a, _ in batch]]
        fb = feats[[where[b] for _, b in batch]]
        if regression:
            outputs = model.predict(fa, fb).cpu()
        else:
            outputs = model.score(model.pair_embedding(fa, fb), q).cpu()
        for (a, b), row in zip(batch, outputs, strict=True):
            R_rel = bank.R[b] @ bank.R[a].T
            baselines.append(float(rotation_angle(R_rel)) * 180 / math.pi)
            if regression:
                best = row
            else:
                best = grid[row.argmax()]
                gt_index = int((grid.reshape(-1, 9) @ R_rel.reshape(9)).argmax())
                nll.append(float(-torch.log_softmax(row, 0)[gt_index]))
            errs.append(float(geodesic_distance(best, R_rel)) * 180 / math.pi)
    errs_t = torch.tensor(errs)
    out = {
        "acc15": float((errs_t < 15).float().mean()),
        "acc30": float((errs_t < 30).float().mean()),
        "median_err": float(errs_t.median()),
        "nll": sum(nll) / len(nll) if nll else float("nan"),
    }
    if per_pair:
        out["errors"] = errs
        out["baselines"] = baselines
    return out


def _progress(step: int, elapsed_s: float, cfg: TrainConfig) -> float:
    """Share of the run done: by steps, or by wall time when a time limit ends the run first."""
    done = step / max(1, cfg.steps)
    if cfg.time_limit_min:
        done = max(done, elapsed_s / (cfg.time_limit_min * 60))
    return min(1.0, done)


def _schedule_lr(step: int, done: float, cfg: TrainConfig) -> float:
    """Linear warm-up, then cosine decay to 5% over the run's progress."""
    if step < cfg.warmup:
        return (step + 1) / cfg.warmup
    return 0.5 * (1 + math.cos(math.pi * done)) * 0.95 + 0.05


def train(
    model: RelPoseModel | RegressionModel,
    train_bank: SequenceBank,
    val_bank: SequenceBank | None,
    out_dir: str | Path,
    cfg: TrainConfig,
    resume: str | Path | None = None,
    meta: dict | None = None,
    progress=None,
) -> Path:
    """Train `model` in place; write `last.pt`, `best.pt`, `log.csv` under `out_dir`.

    The model, the cached trunk activations and the rotations move to `cfg.device`; the forward
    pass runs in `cfg.precision` (`train/device.py`). A run ended by its time limit validates
    once more at its last step, so best.pt also covers the end of the run.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rank, world = _rank_world()
    device = torch.device(cfg.device)
    check_precision(cfg.precision, device)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + rank)
    model.to(device)
    grid = healpix_grid(3).to(device)
    eval_grid = healpix_grid(3)
    trunk_all = train_bank.trunk.to(device)
    R_all = train_bank.R.to(device)

    for p in model.parameters():
        p.requires_grad_(False)
    tail = model.backbone.tail_parameters()
    head = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    for p in tail + head:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(
        [{"params": tail, "lr": cfg.lr * cfg.backbone_lr_scale}, {"params": head, "lr": cfg.lr}],
        weight_decay=cfg.weight_decay,
    )
    scaler = grad_scaler(device, cfg.precision)
    base_lrs = [grp["lr"] for grp in opt.param_groups]
    step, best, elapsed0 = 0, -1.0, 0.0
    if resume:
        ck = read_checkpoint(resume)
        model.load_state_dict({k: v.float() for k, v in ck["state_dict"].items()})
        extra = ck.get("extra", {})
        if "optimizer" in extra:
            opt.load_state_dict(extra["optimizer"])
        step = int(extra.get("step", 0))
        best = float(extra.get("best", -1.0))
        elapsed0 = float(extra.get("elapsed", 0.0))
        logger.info("resumed from %s at step %d", resume, step)

    step_module = TrainStep(model, cfg.shared_negatives)
    runner: nn.Module = step_module
    if world > 1:
        ids = [device.index] if device.type == "cuda" else None
        runner = nn.parallel.DistributedDataParallel(runner, device_ids=ids)
    log_path = out / "log.csv"
    new_log = not log_path.exists() or not resume
    fields = [
        "step",
        "elapsed_s",
        "loss",
        "candidates",
        "lr",
        "pairs_per_s",
        "val_acc15",
        "val_acc30",
        "val_median_err",
        "val_nll",
        "nll",
    ]
    logf = open(log_path, "w" if new_log else "a", newline="")
    if not new_log:  # keep the columns of the log being continued
        with open(log_path, newline="") as f:
            fields = next(csv.reader(f), fields)
    writer = csv.DictWriter(logf, fieldnames=fields, extrasaction="ignore")
    if new_log:
        writer.writeheader()
    t_start = time.time()
    S = train_bank.num_sequences
    views_per_seq = int((train_bank.seq == 0).sum())
    V = min(cfg.views, views_per_seq)
    task = (
        progress.add_task("training", total=cfg.steps, completed=step)
        if progress and rank == 0
        else None
    )
    run_meta = dict(meta or {}, train_config=asdict(cfg), world_size=world)
    ema_loss, ema_parts, t_last, pairs_done = None, {}, time.time(), 0
    bad_steps, k, validated = 0, cfg.candidates, -1

    def checkpoint(name: str) -> None:
        if rank == 0 and isinstance(model, RegressionModel):
            save_regression(model, out / name, meta=dict(run_meta, steps=step))
        elif rank == 0:
            save_checkpoint(
                model,
                out / name,
                meta=dict(run_meta, steps=step),
                extra={
                    "optimizer": opt.state_dict(),
                    "step": step,
                    "best": best,
                    "elapsed": elapsed0 + time.time() - t_start,
                },
            )

    def validate(row: dict | None) -> dict:
        """Score the validation pairs, keep best.pt, and return the log row with the scores."""
        nonlocal best, validated
        metrics = evaluate_pairs(model, val_bank, cfg.val_pairs, eval_grid, seed=1)
        validated = step
        row = row or {
            "step": step,
            "elapsed_s": round(elapsed0 + time.time() - t_start, 1),
            "loss": round(ema_loss, 4) if ema_loss is not None else "",
            "candidates": k,
        }
        row.update({f"val_{key}": round(v, 4) for key, v in metrics.items()})
        logger.info("step %d: %s", step, metrics)
        if metrics["acc30"] + metrics["acc15"] > best:
            best = metrics["acc30"] + metrics["acc15"]
            checkpoint("best.pt")
        return row

    while step < cfg.steps:
        if cfg.time_limit_min and (elapsed0 + time.time() - t_start) > cfg.time_limit_min * 60:
            logger.info("time limit reached at step %d", step)
            if val_bank is not None and rank == 0 and validated != step and step > 0:
                writer.writerow(validate(None))
                logf.flush()
            break
        model.train()
        model.backbone.eval()  # frozen BatchNorm statistics: batches are small and correlated
        done = _progress(step, elapsed0 + time.time() - t_start, cfg)
        k = cfg.candidates_final if done >= 1 - cfg.final_fraction else cfg.candidates
        scale = _schedule_lr(step, done, cfg)
        for grp, lr in zip(opt.param_groups, base_lrs, strict=True):
            grp["lr"] = lr * scale
        seqs = torch.randint(S, (cfg.batch_sequences,), generator=gen)
        rows = []
        for s in seqs.tolist():
            v = train_bank.views_of(s)
            rows.append(v[torch.randperm(len(v), generator=gen)[:V]])
        rows = torch.cat(rows).to(device)
        with autocast(device, cfg.precision):
            loss, _ = runner(trunk_all[rows], R_all[rows], V, k, grid, gen)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        loss_value = float(loss.detach())
        if math.isfinite(loss_value):
            bad_steps = 0
            scaler.unscale_(opt)
            torch.nn.utils.clip_grad_norm_(tail + head, 5.0)
            scaler.step(opt)
            scaler.update()
        else:  # skip the update: one bad batch must not poison the weights
            bad_steps += 1
            if scaler.is_enabled():
                scaler.update(scaler.get_scale() / 2)
            if bad_steps >= MAX_BAD_STEPS:
                logf.close()
                raise RelposeError(
                    f"training diverged: {bad_steps} non-finite losses in a row at step {step} "
                    f"({cfg.precision}); best.pt holds the best validated weights"
                )
        step += 1
        pairs_done += cfg.batch_sequences * V * (V - 1)
        if math.isfinite(loss_value):
            ema_loss = loss_value if ema_loss is None else 0.98 * ema_loss + 0.02 * loss_value
            for key, v in step_module.parts.items():
                ema_parts[key] = v if key not in ema_parts else 0.98 * ema_parts[key] + 0.02 * v
        if task is not None and ema_loss is not None:
            progress.update(
                task, completed=step, description=f"training (loss {ema_loss:.3f}, K={k})"
            )
        row = None
        if step % 50 == 0 and rank == 0 and ema_loss is not None:
            now = time.time()
            row = {
                "step": step,
                "elapsed_s": round(elapsed0 + now - t_start, 1),
                "loss": round(ema_loss, 4),
                "candidates": k,
                "lr": opt.param_groups[1]["lr"],
                "pairs_per_s": round(pairs_done * world / (now - t_last), 1),
                **{key: round(v, 4) for key, v in ema_parts.items()},
            }
            t_last, pairs_done = now, 0
        if val_bank is not None and rank == 0 and (step % cfg.val_every == 0 or step == cfg.steps):
            row = validate(row)
        if row is not None:
            writer.writerow(row)
            logf.flush()
        if step % cfg.ckpt_every == 0:
            checkpoint("last.pt")
    checkpoint("last.pt")
    logf.close()
    if world > 1:
        dist.barrier()
    return out / "last.pt"
