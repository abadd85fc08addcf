"""Checkpoints: our format, the bundled model, and official RelPose checkpoints.

Our format is a `torch.save`d dict::

    {"format": "relpose.checkpoint/1", "config": ModelConfig fields, "state_dict": {...},
     "meta": {"training_data": ..., "command": ..., "steps": ..., ...}}

Tensors may be stored in float16 to keep the bundled file small; they load as float32.
Official checkpoints are what the official trainer saves: `{"state_dict": ..., "iteration", ...}`
(or a bare state dict), keys with or without `module.` prefixes, the paper's key names, and the
positional-encoding bases as a (1, 1, 8) integer buffer.
"""

from __future__ import annotations

import hashlib
import io
import pickle
from pathlib import Path

import torch
from torch import nn

from relpose_cli.config import ModelConfig
from relpose_cli.errors import RelposeError
from relpose_cli.io import atomic_path
from relpose_cli.model.relpose import RelPoseModel

FORMAT = "relpose.checkpoint/1"
BUNDLED = Path(__file__).resolve().parent.parent / "weights" / "relpose-lite0-synthetic.pt"


def save_checkpoint(
    model: RelPoseModel,
    path: str | Path,
    meta: dict | None = None,
    half: bool = False,
    extra: dict | None = None,
) -> Path:
    """Write `model` in our format, atomically; `extra` (optimiser state, step) is for resuming."""
    state = {
        k: (v.half() if half and v.is_floating_point() else v)
        for k, v in model.state_dict().items()
    }
    payload = {
        "format": FORMAT,
        "config": model.config.to_dict(),
        "state_dict": state,
        "meta": meta or {},
    }
    if extra:
        payload["extra"] = extra
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint file into a dict, turning every failure into a one-line RelposeError."""
    path = Path(path)
    if not path.is_file():
        raise RelposeError(f"checkpoint not found: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except (
        RuntimeError,
        EOFError,
        pickle.UnpicklingError,
        ValueError,
        OSError,
        io.UnsupportedOperation,
    ) as e:
        raise RelposeError(
            f"cannot read checkpoint {path}: not a valid PyTorch file ({type(e).__name__})"
        ) from None
    if not isinstance(data, dict):
        raise RelposeError(
            f"cannot read checkpoint {path}: expected a dict, got {type(data).__name__}"
        )
    return data


def _load_strict(model: nn.Module, state: dict, path: Path) -> None:
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing keys {missing[:3]}{'...' if len(missing) > 3 else ''}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected[:3]}{'...' if len(unexpected) > 3 else ''}")
        raise RelposeError(f"checkpoint {path} does not match the architecture: {'; '.join(parts)}")
    for k, v in state.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise RelposeError(
                f"checkpoint {path} does not match the architecture: {k} has shape "
                f"{tuple(v.shape)}, expected {tuple(own[k].shape)}"
            )
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()}, strict=True)


def init_from(model: nn.Module, path: str | Path) -> list[str]:
    """Copy the tensors of our checkpoint at `path` into `model`, for `relpose train --init`.

    The architectures may differ by added modules (e.g. the warp energy): parameters the file
    lacks keep their fresh values and are returned; any tensor of another shape, or any entry
    the model does not have, is an error.
    """
    data = read_checkpoint(path)
    if data.get("format") != FORMAT or "state_dict" not in data:
        raise RelposeError(f"--init {path}: not a relpose checkpoint")
    own = model.state_dict()
    state = data["state_dict"]
    unexpected = [k for k in state if k not in own]
    wrong = [k for k in state if k in own and state[k].shape != own[k].shape]
    if unexpected or wrong:
        bad = (unexpected + wrong)[:3]
        raise RelposeError(f"--init {path}: does not fit this architecture ({', '.join(bad)})")
    model.load_state_dict({**own, **{k: v.to(own[k].dtype) for k, v in state.items()}})
    return [k for k in own if k not in state]


def load_model(path: str | Path | None = None) -> RelPoseModel:
    """Load our checkpoint or an official RelPose one (auto-detected); None = the bundled model."""
    if path is None:
        if not BUNDLED.is_file():
            raise RelposeError(
                "no bundled model in this installation; pass --weights PATH (train one with "
                "`relpose train`)"
            )
        path = BUNDLED
    path = Path(path)
    data = read_checkpoint(path)
    if data.get("format") == FORMAT:
        try:
            config = ModelConfig.from_dict(data["config"])
            state = data["state_dict"]
        except (KeyError, TypeError) as e:
            raise RelposeError(f"checkpoint {path} is missing its {e} entry") from None
        model = RelPoseModel(config, pretrained_backbone=False)
        _load_strict(model, state, path)
    elif isinstance(data.get("state_dict"), dict):
        model = load_official(data["state_dict"], path)
    elif _looks_official(data):  # a bare state dict, which the official trainer also reads
        model = load_official(data, path)
    else:
        raise RelposeError(
            f"checkpoint {path}: neither a relpose nor an official RelPose checkpoint"
        )
    model.eval()
    model.source_path = path  # type: ignore[attr-defined]
    model.meta = data.get("meta", {})  # type: ignore[attr-defined]
    return model


def official_head_layout(state: dict) -> str:
    """'v2' if the MLP's last Linear is `layers.5` (current release), 'v1' if `layers.4`."""
    if "layers.5.weight" in state:
        return "v2"
    if "layers.4.weight" in state:
        return "v1"
    raise RelposeError("official checkpoint has neither layers.5 nor layers.4: not a RelPose head")


def _looks_official(state: dict) -> bool:
    return any(str(k).removeprefix("module.") == "embed_query.weight" for k in state)


def official_bases(value, path: Path | str) -> torch.Tensor:
    """The positional-encoding bases as the official module saves them -> float (L,).

    The official class registers `(2 ** torch.arange(L)).reshape(1, 1, -1)`: shape (1, 1, L),
    integer dtype. Older exports and our own fixtures hold a float (L,); both are accepted.
    """
    if not isinstance(value, torch.Tensor) or value.dim() not in (1, 3) or value.numel() == 0 \
            or value.numel() != value.shape[-1]:
        shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        raise RelposeError(
            f"checkpoint {path} does not match the architecture: embedding has shape {shape}, "
            "expected (1, 1, L) or (L,)"
        )
    return value.reshape(-1).to(torch.float32)


def load_official(state: dict, path: Path | str = "<state dict>") -> RelPoseModel:
    """Build the paper's model (ResNet-50-AA, concat pair encoder) from an official state dict.

    Keys lose their `module.` prefix; `feature_extractor.*` goes to the backbone,
    `embed_feature`/`embed_query`/`layers`/`embedding` to the head. The network keeps seeing the
    row-vector CO3D rotation it was trained on; our OpenCV R_2_from_1 is converted on the way in.
    """
    state = {str(k).removeprefix("module."): v for k, v in state.items()}
    if "embedding" not in state:
        raise RelposeError(f"checkpoint {path} does not match the architecture: "
                           "missing keys ['embedding'] (the positional-encoding bases)")
    bases = official_bases(state["embedding"], path)
    config = ModelConfig(
        backbone="resnet50-aa",
        image_size=224,
        pair_encoder="concat",
        num_bases=bases.numel(),
        head_layout=official_head_layout(state),
        rotation_input="pytorch3d-row",
    )
    renamed = {}
    for k, v in state.items():
        if not isinstance(v, torch.Tensor):
            raise RelposeError(f"checkpoint {path}: entry {k} is not a tensor")
        if k.startswith("feature_extractor."):
            renamed["backbone." + k] = v
        elif k == "embedding":
            renamed["head.encoding.embedding"] = bases
        else:
            renamed["head." + k] = v
    model = RelPoseModel(config, pretrained_backbone=False)
    _load_strict(model, renamed, Path(path))
    return model.eval()


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_id(model: RelPoseModel) -> dict:
    """Name and sha256 of the file a model was loaded from (for cams.json and eval results)."""
    path = getattr(model, "source_path", None)
    if path is None:
        return {"name": "in-memory", "sha256": None}
    return {"name": Path(path).name, "sha256": file_sha256(path)}
