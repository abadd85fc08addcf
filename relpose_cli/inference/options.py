"""The settings of one joint solve, built once (by the CLI, `eval` or a script) and passed down.

Apart from the solvers, and free of torch, so that `relpose solve` can check them before torch
is imported: it starts the photos' geometry first and loads torch beside it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

from relpose_cli.errors import RelposeError
from relpose_cli.inference.frontends import CONFS as FRONTENDS
from relpose_cli.inference.frontends import DEFAULT as DEFAULT_FRONTEND
from relpose_cli.inference.frontends import OFF as FRONTEND_OFF
from relpose_cli.inference.methods import METHODS

GEOMETRY_MODES = ("auto", "off", "only")
FAST_COARSE_LEVEL = 1  # the fast table: full grid at level 1, the best cells refined
FAST_TOP_CELLS = 32


@dataclass(frozen=True)
class SolveOptions:
    """What `relpose solve` decides about the solve, in one typed object.

    method: one of METHODS. seed: the solver's random seed. iterations: coordinate-ascent steps
    (faithful, default 200) / max sweeps (fast, default 10) / gradient-ascent Adam steps
    (default 200). samples: uniform candidates per coordinate-ascent step (faithful default
    250,000, fast default 0; registration default 2,000). faithful: the paper's settings.
    grid_level: HEALPix level of the pairwise table (3 = 36,864 rotations). coarse_level: full
    table only at this level, refined around the best cells (None: 1, or the full grid when
    faithful; equal to grid_level: the full grid). top_cells: coarse cells refined (None: 32).
    geometry: auto (pycolmap's cameras kept, the learned model places the rest) | off | only.
    check: let the learned model drop weakly supported registered cameras it contradicts
    (`learned_check`; off by default: it was wrong more often than right on the battery, and a
    dropped camera is one fewer than COLMAP keeps).
    frontend: the learned front end (a conf of `frontends.CONFS`, hloc-style names such as
    "xfeat+lighterglue") whose matches join SIFT's where SIFT's reconstruction leaves photos
    out, or "off" (SIFT alone).
    """

    method: str = "coordinate-ascent"
    seed: int = 0
    iterations: int | None = None
    samples: int | None = None
    faithful: bool = False
    grid_level: int = 3
    coarse_level: int | None = None
    top_cells: int | None = None
    geometry: str = "auto"
    check: bool = False
    frontend: str = DEFAULT_FRONTEND

    def validate(self) -> SolveOptions:
        """self, or a RelposeError naming the first bad setting (as the CLI option)."""
        if self.method not in METHODS:
            raise RelposeError(f"unknown --method {self.method!r}; choose one of "
                               f"{', '.join(METHODS)}")
        if self.geometry not in GEOMETRY_MODES:
            raise RelposeError(f"--geometry must be one of {', '.join(GEOMETRY_MODES)}, "
                               f"got {self.geometry!r}")
        if self.frontend != FRONTEND_OFF and self.frontend not in FRONTENDS:
            raise RelposeError(f"unknown --frontend {self.frontend!r}; choose one of "
                               f"{', '.join([*FRONTENDS, FRONTEND_OFF])}")
        if self.iterations is not None and self.iterations < 1:
            raise RelposeError(f"--iterations must be at least 1, got {self.iterations}")
        if self.samples is not None and self.samples < 0:
            raise RelposeError(f"--samples must be non-negative, got {self.samples}")
        if not 1 <= self.grid_level <= 4:
            raise RelposeError(f"--grid-level must be 1..4, got {self.grid_level}")
        if self.coarse_level is not None and not 0 <= self.coarse_level <= self.grid_level:
            raise RelposeError(f"--coarse-level must be 0..{self.grid_level}, "
                               f"got {self.coarse_level}")
        if self.top_cells is not None and self.top_cells < 1:
            raise RelposeError(f"top_cells must be at least 1, got {self.top_cells}")
        return self

    def table(self) -> dict[str, Any]:
        """`compute_table`'s level / coarse_level (None = full grid) / top_cells."""
        if self.coarse_level is not None:
            coarse = None if self.coarse_level == self.grid_level else self.coarse_level
        else:
            coarse = None if self.faithful else FAST_COARSE_LEVEL
        top = self.top_cells if self.top_cells is not None else (
            0 if self.faithful else FAST_TOP_CELLS)
        return {"level": self.grid_level, "coarse_level": coarse, "top_cells": top}

    def geometry_frontend(self) -> str | None:
        """The front end `colmap_engine.reconstruct` gets: its conf name, or None (off)."""
        return None if self.frontend == FRONTEND_OFF else self.frontend

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

