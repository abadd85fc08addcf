"""Novel-view registration: add cameras for new images while the existing cameras stay put.

Each new image gets one coordinate-ascent step against the fixed cameras only (the paper's
"equivalent to one iteration of coordinate ascent"), then a few fast sweeps move only the new
cameras against all others. The fixed cameras keep their gauge and their exact rotations.
"""

from __future__ import annotations

import torch
from torch import Tensor

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.so3_grid import uniform_samples
from relpose_cli.inference.scorer import Scorer
from relpose_cli.inference.solvers.coordinate_ascent import (
    coordinate_ascent,
    mode_rotations,
    propose,
    update_camera,
)


@torch.no_grad()
def register(
    scorer: Scorer,
    fixed: dict[int, Tensor],
    new: list[int],
    generator: torch.Generator | None = None,
    *,
    samples: int = 2000,
    sweeps: int = 3,
    num_modes: int = 4,
) -> Tensor:
    """Rotations (N, 3, 3) float64: fixed[i] unchanged, a registered camera for each new i."""
    n = scorer.n
    if not fixed:
        raise RelposeError("registration needs at least one image with an existing camera")
    if set(fixed) & set(new):
        raise RelposeError("an image cannot be both fixed and new")
    if sorted(list(fixed) + list(new)) != list(range(n)):
        raise RelposeError("registration needs every image either fixed or new, exactly once")
    R = torch.eye(3, dtype=torch.float64).repeat(n, 1, 1)
    for i, Ri in fixed.items():
        R[i] = torch.as_tensor(Ri, dtype=torch.float64)
    anchors = sorted(fixed)
    modes = mode_rotations(scorer, num_modes)
    for k in new:
        cands = propose(R, k, anchors, modes)
        if samples:
            cands = torch.cat([cands, uniform_samples(samples, generator, dtype=torch.float64)])
        R[k] = update_camera(scorer, R, k, anchors, cands, generator)[0]
    if sweeps and len(new) > 1:
        R = coordinate_ascent(scorer, R, generator, iterations=sweeps, free=new).rotations
    for i, Ri in fixed.items():
        R[i] = torch.as_tensor(Ri, dtype=torch.float64)
    return R
