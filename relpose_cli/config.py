"""Model configuration: a frozen dataclass with typed defaults and named presets."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from relpose_cli.errors import RelposeError


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of a RelPose energy model; stored inside every checkpoint.

    backbone: "efficientnet-lite0" (ImageNet weights from PyPI, fast on CPU) or "resnet50-aa"
        (the paper's anti-aliased ResNet-50, for official checkpoints).
    pair_encoder: "concat" is the paper's [f(I1), f(I2)] of pooled features; "corr" adds the
        correlation of the two images' spatial feature maps, which carries where each part of
        image 1 went in image 2 and is what makes learning feasible on a CPU budget.
    head_layout: "v2" = LeakyReLU before every Linear of the MLP; "v1" = the official pre-2023
        layout without the last LeakyReLU.
    rotation_input: the convention of the rotation fed to the MLP. "opencv": R_2_from_1 = R2 R1ᵀ;
        "pytorch3d-row": the official R1ᵀR2 of raw CO3D rotations (= F R_1_from_2 F).
    warp: add the sphere-proxy warp energy (`model/warp.py`): the mean similarity between each
        cell of image 1's map and the cell of image 2's map it lands on under the rotation.
    trainable_from: index of the first EfficientNet block that is fine-tuned; earlier blocks are
        frozen (their activations can be cached during training).
    """

    backbone: str = "efficientnet-lite0"
    image_size: int = 160
    pair_encoder: str = "corr"
    spatial_channels: int = 64
    hidden: int = 256
    num_bases: int = 8
    head_layout: str = "v2"
    rotation_input: str = "opencv"
    trainable_from: int = 11
    warp: bool = False

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        """Checkpoint config fields -> ModelConfig. Checkpoints of the frame-energy experiment
        (removed; docs/experiments.md) store `frame`: false is the same architecture and is
        dropped, true is an architecture this version no longer builds."""
        d = dict(d)
        if d.pop("frame", False):
            raise RelposeError(
                "checkpoint uses the frame energy (frame: true), which this version no longer "
                "has; load it with a version before its removal"
            )
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise RelposeError(f"checkpoint config has unknown fields: {sorted(unknown)}")
        return cls(**d)


PRESETS: dict[str, ModelConfig] = {
    "lite0-synthetic": ModelConfig(warp=True),
    "paper": ModelConfig(
        backbone="resnet50-aa", image_size=224, pair_encoder="concat", rotation_input="opencv"
    ),
    "official": ModelConfig(
        backbone="resnet50-aa",
        image_size=224,
        pair_encoder="concat",
        rotation_input="pytorch3d-row",
    ),
}


def preset(name: str) -> ModelConfig:
    """Look up a named preset."""
    if name not in PRESETS:
        raise RelposeError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name]
