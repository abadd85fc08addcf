"""The render factory's modules import each other without a cycle (anywhere in a module)."""

import ast
from pathlib import Path

import relpose_cli

PACKAGE = Path(relpose_cli.__file__).parent


def _imports(path: Path, prefix: str) -> set[str]:
    """Names of the `prefix` modules that `path` imports, at top level or inside functions."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out |= {n for n in names if n.startswith(prefix) and n.count(".") == 2}
    return out


def test_render_factory_has_no_import_cycle():
    prefix = "relpose_cli.synthetic."
    mods = {f"{prefix}{p.stem}": p for p in (PACKAGE / "synthetic").glob("*.py")
            if p.stem != "__init__"}
    graph = {m: _imports(p, prefix) & set(mods) - {m} for m, p in mods.items()}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in graph[m]:
            assert state.get(d) != 1, " -> ".join(path + [m, d])
            if d not in state:
                visit(d, path + [m])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])
    assert "relpose_cli.synthetic.render" in graph and not graph["relpose_cli.synthetic.render"]


def test_data_package_reads_user_input_only():
    """relpose_cli.data (photo folders, CO3D, crops, sampling) does not depend on the renderer."""
    for p in (PACKAGE / "data").glob("*.py"):
        assert not _imports(p, "relpose_cli.synthetic."), p.name


def test_sparse_model_writers_and_exports_import_no_circle():
    """The sparse model's writers take their helpers from io / rotations_np, not from the
    exports that import the sparse model (`export.colmap` -> `export.points` -> it)."""
    sparse = _imports(PACKAGE / "inference" / "sparse_model.py", "relpose_cli.")
    assert not {m for m in sparse if m.startswith("relpose_cli.export.")}, sparse
    assert "relpose_cli.inference.sparse_model" in _imports(PACKAGE / "export" / "points.py",
                                                            "relpose_cli.")
