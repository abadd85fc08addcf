"""Every module of the package is reached from a user path: the package holds what users run.

The imports are walked statically (top level and inside functions) from the entry points: the
`relpose` app with every subcommand module it registers, `python -m relpose_cli`, and the module
commands (`python -m relpose_cli.synthetic.sequences`, `...synthetic.samples`). An experiment
that is not adopted leaves the package; a module nobody reaches fails this test.
"""

import ast
from pathlib import Path

import relpose_cli
from relpose_cli.cli.app import SUBCOMMANDS

PACKAGE = Path(relpose_cli.__file__).parent
ENTRY_POINTS = (
    "relpose_cli.cli.app",
    "relpose_cli.__main__",
    *(f"relpose_cli.cli.{name}_cmd" for name in SUBCOMMANDS),  # app.py imports them by name
    *(f"relpose_cli.{p.relative_to(PACKAGE).with_suffix('').as_posix().replace('/', '.')}"
      for p in PACKAGE.rglob("*.py") if "__name__ == \"__main__\"" in p.read_text()),
)


def _modules() -> dict[str, Path]:
    out = {}
    for p in PACKAGE.rglob("*.py"):
        parts = ("relpose_cli", *p.relative_to(PACKAGE).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imported(path: Path, name: str, modules: dict[str, Path]) -> set[str]:
    """Package modules that the module `name` at `path` imports anywhere in its body."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            names = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            while n:  # importing a.b.c also runs a and a.b
                if n in modules:
                    found.add(n)
                n = n.rpartition(".")[0]
    return found


def _named(name: str) -> set[str]:
    """Modules a package imports by name from a registry: the learned front ends that
    `frontends.load` imports for the confs of `frontends.CONFS`."""
    if name != "relpose_cli.inference.frontends":
        return set()
    from relpose_cli.inference.frontends import CONFS

    return {f"{name}.{conf.module}" for conf in CONFS.values()}


def test_every_package_module_is_reached_from_an_entry_point():
    modules = _modules()
    todo = [m for m in ENTRY_POINTS if m in modules]
    assert len(todo) == len(ENTRY_POINTS), set(ENTRY_POINTS) - set(modules)
    seen = set(todo)
    while todo:
        name = todo.pop()
        for dep in (_imported(modules[name], name, modules) | _named(name)) - seen:
            seen.add(dep)
            todo.append(dep)
    unreached = sorted(set(modules) - seen)
    assert not unreached, f"modules no user path imports: {unreached}"


def test_lower_layers_never_import_the_cli():
    """Only `relpose_cli.cli` (and `__main__`) import `relpose_cli.cli`: the layering is strict."""
    modules = _modules()
    for name, path in modules.items():
        if name.startswith("relpose_cli.cli") or name == "relpose_cli.__main__":
            continue
        bad = {m for m in _imported(path, name, modules) if m.startswith("relpose_cli.cli")}
        assert not bad, f"{name} imports {sorted(bad)}"
