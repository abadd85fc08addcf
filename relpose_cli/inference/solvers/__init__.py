"""Joint solvers: rotations (N, 3, 3) from a Scorer (sequential, MST, coordinate/gradient ascent).
"""

from relpose_cli.inference.methods import METHODS
from relpose_cli.inference.solvers.base import SolverResult
from relpose_cli.inference.solvers.coordinate_ascent import coordinate_ascent
from relpose_cli.inference.solvers.gradient_ascent import gradient_ascent
from relpose_cli.inference.solvers.mst import mst
from relpose_cli.inference.solvers.register import register
from relpose_cli.inference.solvers.sequential import sequential

__all__ = [
    "METHODS",
    "SolverResult",
    "coordinate_ascent",
    "gradient_ascent",
    "mst",
    "register",
    "sequential",
]
