"""Evaluation protocol with fake estimators: averaging, sharding, merge, bad input, CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from test_co3d import write_tiny_co3d
from typer.testing import CliRunner

from relpose_cli.cli import eval_cmd
from relpose_cli.cli.app import app
from relpose_cli.data.co3d import Sequence
from relpose_cli.errors import RelposeError
from relpose_cli.eval import datasets, reports, results
from relpose_cli.eval import evaluate as ev

S = 8
OFF40 = Rotation.from_rotvec(np.radians(40) * np.array([1.0, 0.0, 0.0])).as_matrix()
OFF10 = Rotation.from_rotvec(np.radians(10) * np.array([0.0, 1.0, 0.0])).as_matrix()


def fake_dataset(spec: dict[str, list[int]],
                 seed: int = 0) -> tuple[datasets.InMemoryDataset, dict]:
    """Sequences {category: [n_frames, ...]} whose crops encode (sequence id, frame index)."""
    seqs, images, gt = [], {}, {}
    sid = 0
    for cat, lengths in spec.items():
        for length in lengths:
            R = Rotation.random(length, random_state=seed + sid).as_matrix()
            name = f"s{sid}"
            img = np.zeros((length, S, S, 3), np.uint8)
            img[..., 0] = np.arange(length)[:, None, None]
            img[..., 1] = sid
            images[f"{cat}/{name}"] = img
            gt[sid] = R
            seqs.append(Sequence(name=name, category=cat,
                                 image_paths=[Path(f"{name}/{i}.png") for i in range(length)],
                                 R=R, t=np.zeros((length, 3)), K=np.tile(np.eye(3), (length, 1, 1)),
                                 sizes=np.full((length, 2), S)))
            sid += 1
    return datasets.InMemoryDataset("fake", seqs, images), gt


def fake_estimator(gt: dict) -> ev.Estimator:
    """'coordinate-ascent' = perfect (in another gauge); 'mst' = camera 1 off by 40 degrees;
    'novel-view' = the known cameras plus the new one off by 10 degrees."""

    def estimate(views: ev.Views, method: str) -> np.ndarray:
        frames = views.crops[:, 0, 0, 0].astype(int)
        R = gt[int(views.crops[0, 0, 0, 1])][frames].copy()
        if method == "novel-view":
            assert views.known is not None and np.allclose(views.known, R[:-1])
            R[-1] = OFF10 @ R[-1]
            return R
        if method == "mst":
            R[1] = OFF40 @ R[1]
        G = Rotation.random(random_state=views.seed).as_matrix()
        return R @ G

    return estimate


def _cfg(**kw) -> ev.EvalConfig:
    base = dict(ns=(3, 5), methods=("mst", "coordinate-ascent"), image_size=S, dataset="fake")
    base.update(kw)
    return ev.EvalConfig(**base)


def test_protocol_numbers():
    ds, gt = fake_dataset({"hydrant": [12, 9, 30], "ball": [6], "widget": [4]})
    res = ev.run_evaluation(ds, fake_estimator(gt), _cfg())
    rows = res["rows"]
    assert all("acc15" in r and "acc30" in r for r in rows)
    assert all("acc15" in s and "acc30" in s for s in res["summary"] + res["per_category"])
    for r in rows:
        if r["method"] == "coordinate-ascent":
            assert r["acc15"] == r["acc30"] == 1.0
        else:  # one camera off by 40 degrees
            assert r["acc30"] == pytest.approx(1 - 2 / r["n"])
            assert r["acc15"] == pytest.approx(1 - 2 / r["n"])
    assert res["skipped_too_short"] == {"3": 0, "5": 1}  # widget has 4 frames
    summ = {(s["method"], s["n"], s["group"]): s for s in res["summary"]}
    assert summ[("mst", 5, "seen")]["sequences"] == 3
    assert summ[("mst", 5, "unseen")]["categories"] == 1
    assert summ[("mst", 3, "all")]["categories"] == 3  # hydrant, ball, widget (other)
    assert summ[("mst", 3, "other")]["acc30"] == pytest.approx(1 / 3)


def test_category_mean_is_unweighted():
    ds, gt = fake_dataset({"hydrant": [5, 5, 5], "ball": [5]})
    est = fake_estimator(gt)

    def mixed(views, method):  # ball perfect, hydrant one-off
        cat_is_ball = int(views.crops[0, 0, 0, 1]) == 3
        return est(views, "coordinate-ascent" if cat_is_ball else "mst")

    res = ev.run_evaluation(ds, mixed, _cfg(ns=(5,), methods=("mst",)))
    allrow = next(s for s in res["summary"] if s["group"] == "all")
    assert allrow["acc30"] == pytest.approx((0.6 + 1.0) / 2)  # not (3 * 0.6 + 1) / 4


def test_random_sampling_and_novel_view():
    ds, gt = fake_dataset({"car": [15, 11]})
    cfg = _cfg(ns=(3, 10), sampling="random", methods=("novel-view",), seed=5)
    res = ev.run_evaluation(ds, fake_estimator(gt), cfg)
    for r in res["rows"]:
        assert len(r["frames"]) == r["n"] + 1 and len(set(r["frames"])) == r["n"] + 1
        assert r["acc15"] == 1.0 and r["mean_error"] == pytest.approx(10.0 * 2 * r["n"]
                                                                      / (2 * r["n"]))
    again = ev.run_evaluation(ds, fake_estimator(gt), cfg)
    assert [r["frames"] for r in again["rows"]] == [r["frames"] for r in res["rows"]]


def _strip(res: dict) -> dict:
    out = json.loads(json.dumps(res))
    for r in out["rows"]:
        r.pop("seconds")
    out["config"]["shard"] = None
    return out


def test_two_shards_merged_equal_unsharded():
    ds, gt = fake_dataset({"hydrant": [12, 9, 30, 7], "ball": [6, 8], "book": [5]})
    est = fake_estimator(gt)
    full = ev.run_evaluation(ds, est, _cfg(sampling="random", seed=3))
    shards = [ev.run_evaluation(ds, est, _cfg(sampling="random", seed=3, shard=(k, 2)))
              for k in range(2)]
    assert all(0 < len(s["rows"]) < len(full["rows"]) for s in shards)
    merged = results.merge_results(shards[::-1])
    assert _strip(merged) == _strip(full)
    with pytest.raises(RelposeError, match="missing shard"):
        results.merge_results(shards[:1])
    other = ev.run_evaluation(ds, est, _cfg(sampling="uniform", seed=3, shard=(1, 2)))
    with pytest.raises(RelposeError, match="different 'sampling'"):
        results.merge_results([shards[0], other])
    with pytest.raises(RelposeError, match="inconsistent shards"):
        results.merge_results([shards[0], shards[0]])


def test_nothing_to_evaluate_is_a_clear_error():
    ds, gt = fake_dataset({"hydrant": [4, 6]})
    with pytest.raises(RelposeError, match="fewer frames than every N.*longest sequence has 6"):
        ev.run_evaluation(ds, fake_estimator(gt), _cfg(ns=(10, 20)))
    with pytest.raises(RelposeError, match="unknown method"):
        ev.run_evaluation(ds, fake_estimator(gt), _cfg(methods=("droid-slam",)))
    with pytest.raises(RelposeError, match="K/M"):
        ev.parse_shard("2of3")
    with pytest.raises(RelposeError, match="0 <= K < M"):
        ev.parse_shard("2/2")


def test_reports(tmp_path):
    ds, gt = fake_dataset({"hydrant": [12, 9], "ball": [6]})
    res = ev.run_evaluation(ds, fake_estimator(gt), _cfg())
    md = reports.markdown_report(res)
    assert "| mst | seen |" in md and "N=5" in md and "60.0 / 60.0" in md
    csv = reports.csv_report(res).splitlines()
    assert csv[0].startswith("dataset,category") and len(csv) == 1 + len(res["rows"])
    png = reports.plot_accuracy(res, tmp_path / "acc.png")
    assert png.read_bytes()[:4] == b"\x89PNG"


# --------------------------------------------------------------------------------- CLI


@pytest.fixture
def fake_models(monkeypatch):
    """CLI runs without a network: no model, the estimator maps CO3D crops back to their GT."""

    def fake_model_estimator(model, regression, opts=None):
        def estimate(views, method):
            # the CLI test fixture's rotations are recovered from the source file names
            R = np.stack([_GT[str(p)] for p in views.paths])
            if method == "mst":
                R[1] = OFF40 @ R[1]
            return R

        return estimate

    monkeypatch.setattr(eval_cmd, "_load_models", lambda *a: (None, None))
    monkeypatch.setattr(eval_cmd, "model_estimator", fake_model_estimator)


_GT: dict[str, np.ndarray] = {}


def _co3d(tmp_path: Path) -> Path:
    from relpose_cli.data.co3d import Co3dDataset

    root = tmp_path / "co3d"
    root.mkdir()
    write_tiny_co3d(root, {"hydrant": [("a", 8, 0.9), ("b", 9, 0.9), ("c", 7, 0.9)],
                           "ball": [("d", 10, 0.9), ("e", 6, 0.9)]})
    for s in Co3dDataset(root, split="all").sequences():
        for p, R in zip(s.image_paths, s.R, strict=True):
            _GT[str(p)] = R
    return root


def test_cli_run_shard_and_merge(tmp_path, fake_models):
    root = _co3d(tmp_path)
    runner = CliRunner()
    base = ["eval", "--dataset", "co3d", "--root", str(root), "--split", "all", "--n", "3,5",
            "--method", "mst,coordinate-ascent", "--sampling", "random"]
    r = runner.invoke(app, base + ["--out", str(tmp_path / "full.json"),
                                   "--csv", str(tmp_path / "rows.csv"),
                                   "--markdown", str(tmp_path / "t.md"),
                                   "--plot", str(tmp_path / "acc.png")])
    assert r.exit_code == 0, r.output
    assert "Acc@15 / Acc@30" in r.output
    full = json.loads((tmp_path / "full.json").read_text())
    assert all("acc15" in x and "acc30" in x for x in full["summary"] + full["rows"])
    assert (tmp_path / "acc.png").is_file() and (tmp_path / "t.md").is_file()
    for k in range(2):
        r = runner.invoke(app, base + ["--shard", f"{k}/2", "-q",
                                       "--out", str(tmp_path / f"part{k}.json")])
        assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["eval", "merge", str(tmp_path / "part0.json"),
                            str(tmp_path / "part1.json"), "--out", str(tmp_path / "m.json"), "-q"])
    assert r.exit_code == 0, r.output
    merged = json.loads((tmp_path / "m.json").read_text())
    assert _strip(merged) == _strip(full)


def test_cli_help_and_bad_input(tmp_path, fake_models):
    runner = CliRunner()
    assert runner.invoke(app, ["eval", "--help"]).exit_code == 0
    h = runner.invoke(app, ["eval", "merge", "--help"])
    assert h.exit_code == 0 and "Merge shard results" in h.output
    r = runner.invoke(app, ["eval", "--dataset", "co3d", "--root", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "root not found" in r.output
    root = _co3d(tmp_path)
    r = runner.invoke(app, ["eval", "--dataset", "co3d", "--root", str(root),
                            "--categories", "teddybear"])
    assert r.exit_code == 2 and "teddybear" in r.output
    r = runner.invoke(app, ["eval", "--dataset", "co3d", "--root", str(root), "--split", "all",
                            "--n", "50"])
    assert r.exit_code == 2 and "nothing evaluated" in r.output
    r = runner.invoke(app, ["eval", "--dataset", "co3d", "--root", str(root), "--split", "all",
                            "--n", "3,9", "-q", "--out", str(tmp_path / "o.json")])
    assert r.exit_code == 0
    assert json.loads((tmp_path / "o.json").read_text())["skipped_too_short"]["9"] == 3
    (root / "ball" / "sequence_annotations.jgz").write_bytes(b"garbage")
    r = runner.invoke(app, ["eval", "--dataset", "co3d", "--root", str(root)])
    assert r.exit_code == 2 and "sequence_annotations.jgz" in r.output
    r = runner.invoke(app, ["eval", "merge", str(tmp_path / "nope.json"), "--out", "x.json"])
    assert r.exit_code == 2 and "not found" in r.output


# ------------------------------------------------------------------ regression baseline


class _FlatBackbone(torch.nn.Module):
    out_channels = 12

    def forward(self, x):
        return torch.nn.functional.adaptive_avg_pool2d(x, 2).flatten(1)


def test_regression_model_and_mst_linking():
    from relpose_cli.model.regression import (
        RegressionModel,
        link_mst,
        predict_all_pairs,
        regression_loss,
    )

    model = RegressionModel(_FlatBackbone(), image_size=16, hidden=32).eval()
    layers = [m for m in model.mlp.modules() if isinstance(m, torch.nn.Linear)]
    assert len(layers) == 6 and layers[3].in_features == 32 + 24  # skip connection
    pred = predict_all_pairs(model, torch.randn(4, 3, 16, 16))
    assert pred.shape == (4, 4, 3, 3)
    assert torch.allclose(pred @ pred.transpose(-1, -2), torch.eye(3, dtype=pred.dtype).expand(
        4, 4, 3, 3), atol=1e-5)
    # Exact pairwise relative rotations link back to the cameras (up to the gauge).
    R = torch.as_tensor(Rotation.random(5, random_state=0).as_matrix())
    rel = R[None] @ R[:, None].transpose(-1, -2)  # rel[i, j] = R_j R_iᵀ
    rel_t = R @ R.transpose(-1, -2)
    assert rel.shape == (5, 5, 3, 3) and rel_t.shape == (5, 3, 3)
    out = link_mst(rel)
    from relpose_cli.eval.metrics import relative_rotation_errors

    assert relative_rotation_errors(out, R).max() < 1e-4
    assert torch.allclose(out[0], torch.eye(3, dtype=out.dtype))
    g = regression_loss(R, R.flip(0))
    assert g > 0 and regression_loss(R, R) < 1e-3
    assert regression_loss(R, R, "frobenius") < 1e-12


# ------------------------------------------------- the real pipeline with a tiny model


def test_cli_tiny_model_synthetic_and_folder(tmp_path):
    from PIL import Image

    from relpose_cli.model.relpose import tiny_model
    from relpose_cli.model.weights import save_checkpoint

    torch.set_num_threads(1)
    ckpt = save_checkpoint(tiny_model(32), tmp_path / "tiny.pt")
    runner = CliRunner()
    common = ["--weights", str(ckpt), "--image-size", "32", "--n", "3", "--iterations", "1",
              "--samples", "0", "-q"]
    r = runner.invoke(app, ["eval", "--dataset", "synthetic", "--objects", "1", "--views", "4",
                            "--method", "mst,novel-view", "--out", str(tmp_path / "syn.json"),
                            *common])
    assert r.exit_code == 0, r.output
    syn = json.loads((tmp_path / "syn.json").read_text())
    assert {s["group"] for s in syn["summary"]} == {"seen", "unseen", "all"}
    assert {x["method"] for x in syn["rows"]} == {"mst", "novel-view"}
    # a photo folder with cameras_gt.json (DESIGN.md format)
    photo = tmp_path / "photos" / "toy"
    (photo / "images").mkdir(parents=True)
    frames = []
    for k, R in enumerate(Rotation.random(4, random_state=1).as_matrix()):
        img = np.full((30, 40, 3), 60 * k, np.uint8)
        Image.fromarray(img).save(photo / "images" / f"{k}.png")
        frames.append({"file": f"images/{k}.png", "width": 40, "height": 30,
                       "K": np.eye(3).tolist(), "R": R.tolist(), "t": [0, 0, 1]})
    (photo / "cameras_gt.json").write_text(json.dumps(
        {"convention": "opencv world-to-camera: x_cam = R @ X_world + t", "frames": frames}))
    r = runner.invoke(app, ["eval", "--dataset", "folder", "--root", str(tmp_path / "photos"),
                            "--method", "coordinate-ascent", "--out", str(tmp_path / "f.json"),
                            *common])
    assert r.exit_code == 0, r.output
    rows = json.loads((tmp_path / "f.json").read_text())["rows"]
    assert [(x["category"], x["n"], x["group"]) for x in rows] == [("toy", 3, "other")]


def test_synthetic_renders_without_background_photos_say_so(monkeypatch, caplog):
    import logging

    from relpose_cli.eval.datasets import synthetic_dataset
    from relpose_cli.synthetic import backgrounds

    monkeypatch.setattr(backgrounds, "_photo_paths", lambda: ())
    with caplog.at_level(logging.WARNING, logger="relpose"):
        synthetic_dataset(n_objects=1, n_views=3, image_size=32, categories=["ball"])
    warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1 and "no background photos" in warnings[0].getMessage()


@pytest.fixture
def battery(monkeypatch):
    """bench/battery.py as a module (it puts bench/ on sys.path: undone after the test)."""
    import importlib.util
    import sys

    monkeypatch.setattr(sys, "path", list(sys.path))
    path = Path(__file__).resolve().parents[1] / "bench" / "battery.py"
    spec = importlib.util.spec_from_file_location("battery_under_test", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("common", None)


def _entry(registered: int, acc30: float) -> dict:
    return {"registered": registered, "acc15": acc30 / 2, "acc30": acc30}


def test_battery_keeps_each_mappers_median_run_by_acc30(battery):
    runs = [{"seconds": 1.0, "incremental": _entry(3, 0.5), "global": _entry(2, 0.3)},
            {"seconds": 1.0, "incremental": _entry(1, 0.1), "global": _entry(5, 0.3)},
            {"seconds": 1.0, "incremental": _entry(4, 0.9), "global": _entry(0, 0.2)}]
    row = battery.median_runs(runs, 3.0)
    assert row["incremental"] == _entry(3, 0.5)  # the middle Acc@30, with its registrations
    assert row["global"] == _entry(2, 0.3)  # a tie: the first run of the two
    assert row["runs"] == runs and row["seconds"] == 3.0


def test_battery_report_takes_reference3_and_the_hloc_reference(battery, tmp_path, capsys):
    cell = {"set": "posed/x", "n": 5, "draw": "uniform", "seconds": 1.0}
    rows = [{"method": "reference", "incremental": _entry(5, 0.1), "global": _entry(0, 0.0)},
            {"method": "reference3", "incremental": _entry(5, 0.6), "global": _entry(0, 0.0),
             "runs": []},
            {"method": "default", "acc30": 0.7, "acc15": 0.5, "kept": 5},
            {"method": "hloc", "incremental": _entry(5, 0.4), "global": _entry(5, 0.9),
             "runs": []}]
    (tmp_path / "rows.jsonl").write_text("".join(json.dumps({**cell, **r}) + "\n"
                                                 for r in rows))
    battery.report([tmp_path / "rows.jsonl"])
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if ln.startswith("| posed/x | 5 |"))
    cols = [c.strip() for c in line.strip("|").split("|")]
    assert cols[3:5] == ["60 (30)", "0 (0)"]  # reference3's, not reference's
    assert cols[10:] == ["90 (45)", "5.0 / 5.0", "1"]  # hloc: its better mapper, the global
    assert "N = 5: 70.0 % (1 cells)" in out
    assert "| 5 | 1 | 0 | 0 | 1 |" in out.split("the hloc reference")[1]  # 70 against 90
