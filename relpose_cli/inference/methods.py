"""Names of the joint solvers in `relpose_cli.inference.solvers`.

Apart from the solvers so that the CLI can check --method before torch is imported: `relpose
solve` starts the photos' geometry first and loads torch beside it.
"""

METHODS = ("sequential", "mst", "coordinate-ascent", "gradient-ascent")
