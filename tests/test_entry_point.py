"""The console entry point in a real process: exit codes and complete output after its fast exit."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SAMPLES = Path(__file__).resolve().parents[1] / "sample_images"


def _run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "relpose_cli", *args], capture_output=True, text=True,
        timeout=timeout,
    )


def test_version_exits_zero() -> None:
    res = _run("--version")
    assert res.returncode == 0
    assert res.stdout.strip().startswith("relpose ")


def test_unknown_command_exits_two() -> None:
    res = _run("bogus")
    assert res.returncode == 2
    assert "No such command" in res.stderr


def test_error_is_one_line_with_nonzero_exit(tmp_path: Path) -> None:
    missing = tmp_path / "missing"
    res = _run("solve", str(missing), "--out", str(tmp_path / "c.json"))
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == [f"error: photo folder not found: {missing}"]
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "c.json").exists()


def test_solve_writes_everything_before_exiting(tmp_path: Path) -> None:
    out, ply = tmp_path / "cams.json", tmp_path / "cams.ply"
    res = _run("solve", str(SAMPLES / "robot"), "--out", str(out), "--ply", str(ply),
               "--geometry", "off")
    assert res.returncode == 0, res.stderr
    cams = json.loads(out.read_text())
    assert len(cams["images"]) == len(list((SAMPLES / "robot" / "images").iterdir()))
    assert ply.read_bytes().startswith(b"ply")
    assert "Acc@30" in res.stdout and f"wrote {out}" in res.stdout.replace("\n", "")
