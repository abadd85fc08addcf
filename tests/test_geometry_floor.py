"""COLMAP's own pipeline as the floor of `relpose solve`: where its defaults register every
view of a walk-around, the default solve keeps every view from the geometry; both mappers
run on one matched database; without pycolmap or with a failed reconstruction the solve is
the learned model's, with one warning line."""

from __future__ import annotations

import logging
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from scenes import hide_module, render_walk  # tests/scenes.py

from relpose_cli import api
from relpose_cli.eval.colmap_baseline import run_colmap_mappers
from relpose_cli.inference import colmap_engine

W, H, FOCAL, DIST = 540, 960, 768.0, 2.6  # a phone held upright


@pytest.fixture(scope="module")
def walk_540x960(tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    """Six 540x960 views walking around the box in its room, 10° apart -> (folder, truth R)."""
    folder = tmp_path_factory.mktemp("walk540")
    (folder / "images").mkdir()
    _, Rs, _ = render_walk(folder / "images", 6, W, H, FOCAL, DIST, 10, lambda k: 20 + 2 * k)
    return folder, list(Rs)


def _max_error(R: np.ndarray, truth: list[np.ndarray]) -> float:
    worst = 0.0
    for a in range(len(truth)):
        for b in range(a + 1, len(truth)):
            M = (R[b] @ R[a].T).T @ (truth[b] @ truth[a].T)
            worst = max(worst, math.degrees(math.acos(np.clip((np.trace(M) - 1) / 2, -1, 1))))
    return worst


def test_where_colmaps_defaults_register_every_view_the_solve_keeps_every_view(walk_540x960):
    pytest.importorskip("pycolmap")
    folder, truth = walk_540x960
    names = sorted(p.name for p in (folder / "images").iterdir())
    with tempfile.TemporaryDirectory() as tmp:
        reference = run_colmap_mappers(folder / "images", Path(tmp), names, 0,
                                       max_image_size=1000)
    assert max(len(r) for r in reference.values()) == len(names)
    sol = api.solve(folder)
    assert [f["source"] for f in sol.fields] == ["reconstruction"] * len(names)
    assert _max_error(sol.cameras.R, truth) < 2.0
    assert sol.cameras.meta["model"] is None  # every camera placed: no model loaded


def test_a_walk_around_the_geometry_places_needs_no_automatic_boxes(walk_540x960, monkeypatch):
    """The boxes only crop the learned model's inputs and tell a turntable: where the border
    strips show a walk around and the geometry places every photo, none is found (cams.json
    says whole, what was used), unless asked for (--save-boxes)."""
    pytest.importorskip("pycolmap")
    from relpose_cli.data import folder as photo_folder

    folder, _ = walk_540x960
    calls = []
    real = photo_folder.auto_boxes
    monkeypatch.setattr(photo_folder, "auto_boxes", lambda paths: calls.append(1) or real(paths))
    sol = api.solve(folder)
    assert calls == [] and sol.photos.box_sources == ["whole"] * 6
    assert [f["source"] for f in sol.fields] == ["reconstruction"] * 6
    sol = api.solve(folder, find_boxes=True)
    assert calls == [1] and "auto" in sol.photos.box_sources


def test_where_the_geometry_places_every_photo_torch_is_never_imported(walk_540x960, tmp_path):
    """The command as people run it, its table, cams.json and COLMAP export included."""
    pytest.importorskip("pycolmap")
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "relpose_cli", "solve",
                          str(walk_540x960[0]), "--out", str(tmp_path / "cams.json"),
                          "--colmap", str(tmp_path / "sparse")],
                         capture_output=True, text=True, check=True)
    imported = {line.rsplit("|", 1)[-1].strip() for line in out.stderr.splitlines()
                if line.startswith("import time:")}
    assert "relpose_cli.export.colmap" in imported and "torch" not in imported
    assert (tmp_path / "sparse" / "images.txt").is_file()


def test_both_mappers_run_on_one_matched_database(walk_540x960, monkeypatch):
    """Where the incremental mapper leaves photos out (here: made to fail), the global one runs
    on the same matched database; where it registers every photo, the global one is skipped."""
    pytest.importorskip("pycolmap")
    folder, _ = walk_540x960
    paths = sorted((folder / "images").iterdir())
    seen = []
    real = colmap_engine.run_mapper

    def spy(pycolmap, database, images, out, mapper, seed):
        seen.append((mapper, Path(database)))
        return real(pycolmap, database, images, out, mapper, seed)

    monkeypatch.setattr(colmap_engine, "run_mapper", spy)
    rec = colmap_engine.reconstruct(paths, [(W, H)] * len(paths))
    assert [m for m, _ in seen] == ["incremental"] and rec.counts == {"incremental": 6}

    def failing(pycolmap, database, images, out, mapper, seed):
        if mapper == "incremental":
            seen.append((mapper, Path(database)))
            raise RuntimeError("no initial pair")
        return spy(pycolmap, database, images, out, mapper, seed)

    seen.clear()
    monkeypatch.setattr(colmap_engine, "run_mapper", failing)
    rec = colmap_engine.reconstruct(paths, [(W, H)] * len(paths))
    assert [m for m, _ in seen] == ["incremental", "global"]
    assert len({db for _, db in seen}) == 1  # one extraction and matching for both
    assert rec.counts == {"incremental": 0, "global": 6} and rec.mapper == "global"


def _learned_only_with_one_warning(folder: Path, caplog) -> None:
    with caplog.at_level(logging.WARNING, logger="relpose"):
        sol = api.solve(folder)
    assert {f["source"] for f in sol.fields} == {"learned"}
    assert sol.cameras.meta["solver"]["colmap_used"] is False
    warnings = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(warnings) == 1, warnings


def test_without_pycolmap_the_solve_is_learned_with_one_warning(walk_540x960, monkeypatch,
                                                                caplog):
    hide_module(monkeypatch, "pycolmap")
    _learned_only_with_one_warning(walk_540x960[0], caplog)


def test_a_failed_reconstruction_gives_the_learned_solve_with_one_warning(walk_540x960,
                                                                         monkeypatch, caplog):
    pycolmap = pytest.importorskip("pycolmap")

    def broken(*args, **kwargs):
        raise RuntimeError("disk I/O error")

    monkeypatch.setattr(pycolmap, "extract_features", broken)
    _learned_only_with_one_warning(walk_540x960[0], caplog)


def test_choose_keeps_the_most_registered_then_shared_then_incremental():
    from relpose_cli.inference.colmap_engine import Reconstruction, choose

    def rec(n: int, label: str) -> tuple[Reconstruction, None]:
        return Reconstruction({k: np.eye(3) for k in range(n)}, mapper=label), None

    def kept(counts: dict[str, int]) -> str:
        best, _ = choose({m: rec(n, m) for m, n in counts.items()})
        assert best.counts == counts
        return best.mapper

    assert kept({"incremental": 4, "global": 5}) == "global"
    assert kept({"incremental": 5, "global": 5}) == "incremental"
    assert kept({"incremental": 3, "global": 3, "incremental/per-image": 3,
                 "global/per-image": 4}) == "global/per-image"
    assert kept({"incremental": 2, "global": 4, "incremental/per-image": 4,
                 "global/per-image": 4}) == "global"


def _region_calls(tmp_path, monkeypatch, registered, masks: bool, still: bool,
                  border: bool | None = None):
    """api._reconstruction on a 4-photo set with a fake reconstruction registering
    `registered(boxes, masks)` photos -> (the region of each call, the kept count, the set).
    still: what the boxes say of the background; border: what its border strips say (`still`
    unless given)."""
    from PIL import Image

    from relpose_cli.data import background, folder
    from relpose_cli.data.folder import load_photo_set
    from relpose_cli.progress import progress

    (tmp_path / "images").mkdir(parents=True)
    for k in range(4):
        Image.new("RGB", (64, 48), (40 * k, 90, 160)).save(tmp_path / "images" / f"{k}.png")
        if masks:
            (tmp_path / "masks").mkdir(exist_ok=True)
            mask = np.zeros((48, 64), np.uint8)
            mask[10:40, 16:48] = 255
            Image.fromarray(mask).save(tmp_path / "masks" / f"{k}.png")
    calls = []

    def fake(paths, sizes, boxes=None, orientations=None, seed=0, masks=None, beside=None,
             **_):
        calls.append("masks" if masks else "boxes" if boxes else "whole")
        if beside is not None:
            beside()
        n = registered(boxes, masks)
        return colmap_engine.Reconstruction({k: np.eye(3) for k in range(n)})

    monkeypatch.setattr(colmap_engine, "reconstruct", fake)
    monkeypatch.setattr(background, "still_background", lambda *a: still)
    monkeypatch.setattr(background, "may_stand_still",
                        lambda *a: still if border is None else border)
    monkeypatch.setattr(folder, "auto_boxes", lambda paths: ([(8.0, 6.0, 56.0, 42.0)] * 4,
                                                             ["auto"] * 4))
    photo_set = load_photo_set(tmp_path, box="whole")
    with progress(quiet=True) as bar:
        recon, _ = api._reconstruction(photo_set, None, 0, bar, auto=not masks)
    return calls, len(recon.rotations), photo_set


def test_a_walk_around_short_of_photos_tries_the_masks_and_keeps_the_larger(tmp_path,
                                                                             monkeypatch):
    """The floor's reference takes the set's masks: where the whole photos leave photos out,
    the features inside the masks are tried too, and the one registering more is kept."""
    calls, kept, _ = _region_calls(tmp_path / "a", monkeypatch,
                                   lambda b, m: 4 if m else 2, masks=True, still=False)
    assert calls == ["whole", "masks"] and kept == 4
    calls, kept, _ = _region_calls(tmp_path / "b", monkeypatch,
                                   lambda b, m: 1 if m else 3, masks=True, still=False)
    assert calls == ["whole", "masks"] and kept == 3
    calls, _, _ = _region_calls(tmp_path / "c", monkeypatch, lambda b, m: 4, masks=True,
                                still=False)
    assert calls == ["whole"]  # every photo placed: nothing more to try
    calls, _, _ = _region_calls(tmp_path / "d", monkeypatch, lambda b, m: 2, masks=True,
                                still=True)
    assert calls == ["masks"]  # a turntable: the objects only, from the start


def test_automatic_boxes_wait_for_a_border_that_may_stand_still(tmp_path, monkeypatch):
    """Without boxes or masks the whole photos are reconstructed while their border strips are
    read; only where a strip may stand still are the boxes found beside it, and a still
    background found with them reconstructs again on the objects only."""
    calls, _, photo_set = _region_calls(tmp_path / "a", monkeypatch, lambda b, m: 4,
                                        masks=False, still=False)
    assert calls == ["whole"] and photo_set.box_sources == ["whole"] * 4  # not needed
    calls, _, photo_set = _region_calls(tmp_path / "b", monkeypatch, lambda b, m: 4,
                                        masks=False, still=True)
    assert calls == ["whole", "boxes"] and photo_set.box_sources == ["auto"] * 4
    calls, _, photo_set = _region_calls(tmp_path / "c", monkeypatch, lambda b, m: 4,
                                        masks=False, still=False, border=True)
    assert calls == ["whole"] and photo_set.box_sources == ["auto"] * 4
