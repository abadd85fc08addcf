"""bench/train_on_gpu.sh: the smoke run of the GPU training path on the CPU, and its refusals."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "bench" / "train_on_gpu.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _run(args: list[str], tmp_path: Path, timeout: int = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHON=sys.executable, RELPOSE_GPU_WORK=str(tmp_path / "work"),
               OUT=str(tmp_path / "out"), PYTHONPATH=str(ROOT))
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=tmp_path)


def test_smoke_run_writes_a_float16_checkpoint_that_pairwise_loads(tmp_path):
    res = _run(["--smoke"], tmp_path)
    assert res.returncode == 0, (res.stdout + res.stderr)[-3000:]
    out = tmp_path / "out"
    assert sorted(p.name for p in out.iterdir()) == [
        "bands.md", "curve.png", "log.csv", "relpose-gpu.pt", "run.log", "summary.json"]
    ckpt = out / "relpose-gpu.pt"
    assert ckpt.stat().st_size <= 16 * 2**20
    data = torch.load(ckpt, map_location="cpu", weights_only=True)
    floats = [v for v in data["state_dict"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    assert "extra" not in data  # no optimiser state travels back
    assert data["meta"]["train_config"]["device"] == "cpu"
    assert "do not bundle" in (out / "bands.md").read_text() or "bundle it" in (
        out / "bands.md").read_text()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "smoke" and summary["train_shards"] >= 1 and summary["steps"] >= 1

    images = sorted((ROOT / "sample_images" / "mug" / "images").iterdir())
    dist = tmp_path / "dist.json"
    res = subprocess.run(
        [sys.executable, "-m", "relpose_cli", "pairwise", str(images[0]), str(images[1]),
         "--weights", str(ckpt), "--json", str(dist)],
        capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    modes = json.loads(dist.read_text())["modes"]
    assert modes and all(0 <= m["probability"] <= 1 for m in modes)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_gpu_run_without_cuda_fails_in_one_line_before_writing(tmp_path):
    res = _run(["1"], tmp_path, timeout=120)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "no CUDA device" in lines[0] and "Traceback" not in res.stderr
    assert not (tmp_path / "work").exists() and not (tmp_path / "out").exists()


@pytest.mark.parametrize("args", [[], ["0"], ["ten"], ["--smoke", "2"]])
def test_bad_arguments_print_the_usage(tmp_path, args):
    res = _run(args, tmp_path, timeout=60)
    assert res.returncode == 2 and "usage: bench/train_on_gpu.sh" in res.stderr
