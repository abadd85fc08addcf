"""Atomic file output: a temporary file (or folder) beside the target, renamed onto it."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from relpose_cli.errors import RelposeError


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto `path` only on success.

    A failed or interrupted write leaves nothing at `path` (and no temporary file behind).
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise RelposeError(f"cannot write {path}: folder {parent} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    except OSError as e:
        raise RelposeError(f"cannot write {path}: {e.strerror}") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.is_file():  # mkstemp makes 0600 files; give outputs the usual umask mode
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp_path, 0o666 & ~umask)
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write `text` to `path` atomically and return the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


@contextlib.contextmanager
def atomic_folder(folder: Path) -> Iterator[Path]:
    """Yield a temporary folder; on success its files replace those in `folder` (created if
    missing, other files there are left alone). On failure nothing in `folder` changes."""
    parent = folder.parent if str(folder.parent) else Path(".")
    if not parent.is_dir():
        raise RelposeError(f"cannot write {folder}: folder {parent} does not exist")
    if folder.exists() and not folder.is_dir():
        raise RelposeError(f"cannot write a COLMAP model to {folder}: it is a file")
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=parent))
    try:
        yield tmp
        if not folder.exists():
            os.rename(tmp, folder)
        else:
            for p in sorted(tmp.iterdir()):
                os.replace(p, folder / p.name)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
