"""Where training runs: the device, its mixed precision, and the checks that both exist.

The forward pass runs under `torch.autocast` in bf16 or fp16 when asked (the backward pass
follows it); fp16 also scales the loss (`torch.amp.GradScaler`), because its gradients underflow
without. Validation always runs in fp32, so checkpoints are chosen on full-precision scores.
"""

from __future__ import annotations

import contextlib

import torch

from relpose_cli.errors import RelposeError

PRECISIONS = ("fp32", "bf16", "fp16")
_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_device(name: str) -> torch.device:
    """'cpu', 'cuda', 'cuda:N' or 'auto' (CUDA when there is one) -> a device of this machine."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        device = torch.device(name)
    except RuntimeError:
        raise RelposeError(f"unknown device {name!r}; use cpu, cuda, cuda:N or auto") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise RelposeError(
                f"--device {name}: no CUDA device on this machine (torch {torch.__version__}, "
                f"CUDA build {torch.version.cuda or 'none'})"
            )
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise RelposeError(
                f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    elif device.type != "cpu":
        raise RelposeError(f"unsupported device {name!r}; use cpu, cuda, cuda:N or auto")
    return device


def check_precision(precision: str, device: torch.device) -> None:
    """A one-line error for a precision this device cannot train in."""
    if precision not in PRECISIONS:
        raise RelposeError(f"unknown precision {precision!r}; use {', '.join(PRECISIONS)}")
    if precision == "fp16" and device.type != "cuda":
        raise RelposeError("--precision fp16 needs a CUDA device (use bf16 or fp32 on the CPU)")
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise RelposeError("--precision bf16: this GPU has no bfloat16; use fp16")


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """The context the training forward pass runs in: autocast to bf16/fp16, or nothing."""
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=_DTYPES[precision])


def grad_scaler(device: torch.device, precision: str) -> torch.amp.GradScaler:
    """Loss scaling for fp16; a pass-through (enabled=False) for the other precisions."""
    return torch.amp.GradScaler(device.type, enabled=precision == "fp16")
