"""Two-view rotations for the photos no mapper registers (#47 item 2): COLMAP's verified pair
rotations, their energy beside the learned one, and cams.json's `source` "two-view"."""

import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from scenes import faces_scene, render_walk  # tests/scenes.py
from scipy.spatial.transform import Rotation

from relpose_cli.inference.two_view import TwoView, TwoViewTerm, sources


def _angle(A: np.ndarray, B: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))


def test_the_term_peaks_at_the_two_view_rotation_with_its_weight():
    R = Rotation.from_euler("y", 40, degrees=True).as_matrix()
    term = TwoViewTerm(3, {(0, 2): TwoView(R, 120)}, weight=6.0, sigma_deg=5.0)
    near = Rotation.from_euler("y", 45, degrees=True).as_matrix()
    cands = torch.as_tensor(np.stack([R, near, np.eye(3), R.T]))
    e = term.terms(torch.tensor([0, 2, 0]), torch.tensor([2, 0, 1]), cands)
    assert e.shape == (3, 4)
    assert e[0, 0] == pytest.approx(6.0, abs=1e-4)
    assert e[0, 1] == pytest.approx(6.0 * math.exp(-0.5), rel=1e-3)  # one sigma off
    assert e[0, 2] < 1e-3
    assert e[1, 3] == pytest.approx(6.0, abs=1e-4)  # (2, 0) is the reverse: R.T
    assert torch.all(e[2] == 0)  # no two-view rotation for (0, 1)


def test_the_term_widens_on_a_coarse_grid_and_takes_per_pair_candidates():
    R = np.eye(3)
    term = TwoViewTerm(2, {(0, 1): TwoView(R, 50)}, weight=4.0, sigma_deg=5.0)
    off = torch.as_tensor(Rotation.from_euler("x", 15, degrees=True).as_matrix())[None]
    ii, jj = torch.tensor([0]), torch.tensor([1])
    sharp = float(term.terms(ii, jj, off)[0, 0])
    wide = float(term.terms(ii, jj, off, blur=4.0)[0, 0])
    assert sharp < 0.1 < 3.0 < wide
    per_pair = term.terms(ii, jj, off[None])  # (P, Q, 3, 3)
    assert float(per_pair[0, 0]) == pytest.approx(sharp)


def test_one_agreeing_pair_makes_both_photos_two_view():
    rng = np.random.default_rng(0)
    R = Rotation.random(4, random_state=rng).as_matrix()
    pairs = {(0, 1): TwoView(R[1] @ R[0].T, 80),  # agrees
             (2, 3): TwoView(Rotation.from_euler("z", 20, degrees=True).as_matrix()
                             @ R[3] @ R[2].T, 80)}  # 20° off: no
    kinds = ["reconstruction", "learned", "learned", "learned"]
    assert sources(R, kinds, pairs) == ["reconstruction", "two-view", "learned", "learned"]
    pairs[(1, 2)] = TwoView(R[2] @ R[1].T, 40)
    assert sources(R, kinds, pairs) == ["reconstruction", "two-view", "two-view", "learned"]


def test_colmap_verifies_a_rendered_pair_and_gives_its_rotation(tmp_path):
    """A pair 25° apart: COLMAP's verification, run again with the relative pose, gives the
    rotation within a few degrees of the truth."""
    pycolmap = pytest.importorskip("pycolmap")
    from test_learned_frontend import FOCAL, SIZE, _sift_database

    from relpose_cli.inference.two_view import verified_rotations

    names, truth, _ = render_walk(tmp_path, 2, SIZE, SIZE, FOCAL, 2.6, 0, lambda k: 20,
                                  faces_scene, (-50.0, -25.0))
    with tempfile.TemporaryDirectory() as tmp:
        level = pycolmap.logging.minloglevel
        pycolmap.logging.minloglevel = 3
        try:
            database, _, staged = _sift_database(Path(tmp), [tmp_path / n for n in names])
            pairs = verified_rotations(pycolmap, database, Path(tmp), staged, [], 0)
            none = verified_rotations(pycolmap, database, Path(tmp), staged, [0, 1], 0)
        finally:
            pycolmap.logging.minloglevel = level
    assert none == {}  # both registered: nothing to add
    tv = pairs[(0, 1)]
    assert tv.inliers >= 30
    assert _angle(tv.R, truth[1] @ truth[0].T) < 3


def test_a_two_view_cameras_source_is_two_view(tmp_path, monkeypatch):
    """No mapper registers the photos, but COLMAP verified a pair: the solve takes its
    rotation and cams.json says `two-view` for both photos, `learned` for the third."""
    import shutil

    from relpose_cli import api
    from relpose_cli.data.folder import load_photo_set
    from relpose_cli.inference import colmap_engine
    from relpose_cli.inference.colmap_engine import Reconstruction
    from relpose_cli.inference.options import SolveOptions

    sample = Path(__file__).parents[1] / "sample_images/mug"
    folder = tmp_path / "set"
    (folder / "images").mkdir(parents=True)
    names = sorted(p.name for p in (sample / "images").iterdir())[:3]
    for name in names:
        shutil.copy(sample / "images" / name, folder / "images" / name)
    gt = load_photo_set(sample).gt
    # the pair's truth, 15° off about the camera's vertical: a two-view rotation that the
    # learned model alone does not give (as a guessed focal length biases one)
    R_pair = (Rotation.from_euler("y", 15, degrees=True).as_matrix()
              @ gt[names[2]].R @ gt[names[0]].R.T)
    alone = api.solve(folder, SolveOptions(geometry="off")).cameras.R
    assert _angle(alone[2] @ alone[0].T, R_pair) > 8
    recon = Reconstruction(two_view={(0, 2): TwoView(R_pair, 90)})
    monkeypatch.setattr(colmap_engine, "reconstruct", lambda *a, **k: recon)
    sol = api.solve(folder)
    assert [f["source"] for f in sol.fields] == ["two-view", "learned", "two-view"]
    R = sol.cameras.R
    assert _angle(R[2] @ R[0].T, R_pair) < 5
    assert sol.cameras.meta["solver"]["two_view_pairs"] == 1


def test_a_failing_verification_is_one_warning_and_no_pairs(tmp_path, caplog):
    pycolmap = pytest.importorskip("pycolmap")
    from relpose_cli.inference.two_view import verified_rotations

    (tmp_path / "broken.db").write_bytes(b"not a database")
    with caplog.at_level("WARNING", logger="relpose"):
        assert verified_rotations(pycolmap, tmp_path / "broken.db", tmp_path, ["a", "b"], [],
                                  0) == {}
    assert sum("no two-view rotations" in r.message for r in caplog.records) == 1
