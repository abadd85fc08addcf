"""Self-calibration of one shared focal from a synthetic view graph with a known focal."""

import math
from pathlib import Path

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")
if not hasattr(pycolmap, "calibrate_view_graph"):
    pytest.skip("this pycolmap has no calibrate_view_graph", allow_module_level=True)

from relpose_cli.inference.focal_calibration import (  # noqa: E402
    calibrate_focal,
    count_verified_edges,
)

TRUE_FOCAL = 420.0
SIZE = 512


def _aim(center: np.ndarray, target: np.ndarray, roll: float) -> np.ndarray:
    """R_cam_from_world of a camera at `center` looking at `target`, rolled by `roll`."""
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    c, s = math.cos(roll), math.sin(roll)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R


def _write_view_graph(path: Path, pairs: list[tuple[int, int]], n_views: int = 5,
                      seed: int = 0, aim_jitter: float = 0.5) -> None:
    """A matched database: 300 points in a unit ball seen by `n_views` cameras 25° apart around
    it (elevations -10°, 0°, 10°), one shared SIMPLE_RADIAL camera whose true focal is
    TRUE_FOCAL but stored as 1.4× that with no prior (as extract_features leaves a photo without
    EXIF), keypoints with 0.3 px noise, and matches on `pairs`, then pycolmap's own two-view
    verification. The cameras aim up to `aim_jitter` off the centre: optical axes through one
    point are the degenerate case of focal-from-F."""
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(300, 3))
    points *= (rng.random(300) ** (1 / 3) / np.linalg.norm(points, axis=1))[:, None]
    db = pycolmap.Database.open(path)
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=SIZE, height=SIZE,
                             params=[1.4 * TRUE_FOCAL, SIZE / 2, SIZE / 2, 0.0],
                             has_prior_focal_length=False)
    camera.camera_id = db.write_camera(camera)
    rig = pycolmap.Rig()
    rig.add_ref_sensor(camera.sensor_id)
    rig_id = db.write_rig(rig)
    ids = []
    for k in range(n_views):
        az, el = math.radians(25 * k), math.radians(10 * (k % 3 - 1))
        center = 3.5 * np.array([math.sin(az) * math.cos(el), math.sin(el),
                                 -math.cos(az) * math.cos(el)])
        R = _aim(center, rng.uniform(-aim_jitter, aim_jitter, 3), rng.uniform(-0.3, 0.3))
        cam_points = (points - center) @ R.T
        uv = TRUE_FOCAL * cam_points[:, :2] / cam_points[:, 2:] + SIZE / 2
        assert np.all((uv > 0) & (uv < SIZE))
        image_id = db.write_image(pycolmap.Image(name=f"{k:03d}.png", camera_id=camera.camera_id))
        frame = pycolmap.Frame()
        frame.rig_id = rig_id
        frame.add_data_id(db.read_image(image_id).data_id)
        db.write_frame(frame)
        uv += rng.normal(scale=0.3, size=uv.shape)
        db.write_keypoints(image_id, uv.astype(np.float32))
        ids.append(image_id)
    matches = np.repeat(np.arange(len(points), dtype=np.uint32)[:, None], 2, axis=1)
    for a, b in pairs:
        db.write_matches(ids[a], ids[b], matches)
    db.close()
    pycolmap.geometric_verification(path)


def _focal_in(path: Path) -> float:
    db = pycolmap.Database.open(path)
    try:
        return float(db.read_all_cameras()[0].mean_focal_length())
    finally:
        db.close()


def test_recovers_the_true_focal_from_a_wrong_guess(tmp_path):
    db = tmp_path / "database.db"
    _write_view_graph(db, [(a, b) for a in range(5) for b in range(a + 1, 5)])
    assert count_verified_edges(pycolmap, db) == 10
    focal = calibrate_focal(pycolmap, db)
    assert focal is not None
    assert abs(focal / TRUE_FOCAL - 1) < 0.05
    # written back, so the mapper starts from it
    assert _focal_in(db) == pytest.approx(focal, rel=1e-6)


def test_three_edges_are_enough(tmp_path):
    db = tmp_path / "database.db"
    _write_view_graph(db, [(0, 1), (1, 2), (0, 2)], n_views=3, seed=1)
    assert count_verified_edges(pycolmap, db) == 3
    focal = calibrate_focal(pycolmap, db, write_back=False)
    assert focal is not None
    assert abs(focal / TRUE_FOCAL - 1) < 0.05
    assert _focal_in(db) == pytest.approx(1.4 * TRUE_FOCAL)  # left alone


def test_fewer_than_three_edges_give_none_and_leave_the_database(tmp_path):
    db = tmp_path / "database.db"
    _write_view_graph(db, [(0, 1), (1, 2)], n_views=3)
    assert count_verified_edges(pycolmap, db) == 2
    assert calibrate_focal(pycolmap, db) is None
    assert _focal_in(db) == pytest.approx(1.4 * TRUE_FOCAL)


def test_pycolmap_errors_give_none(tmp_path):
    assert calibrate_focal(pycolmap, tmp_path / "missing" / "database.db") is None


def test_cameras_aimed_at_one_point_give_none(tmp_path):
    """Optical axes meeting in one point leave the focal unobservable from F: no guess."""
    db = tmp_path / "database.db"
    _write_view_graph(db, [(a, b) for a in range(5) for b in range(a + 1, 5)], aim_jitter=0.0)
    assert calibrate_focal(pycolmap, db) is None
    assert _focal_in(db) == pytest.approx(1.4 * TRUE_FOCAL)


def test_a_contradicting_check_mapper_keeps_its_own_focal(tmp_path, monkeypatch):
    """The starts agree but the check mapper's bundle adjustment does not: no calibrated
    focal, and the mapper's own is returned beside it for the caller to weigh."""
    from relpose_cli.inference import focal_calibration

    db = tmp_path / "database.db"
    _write_view_graph(db, [(a, b) for a in range(5) for b in range(a + 1, 5)])
    monkeypatch.setattr(focal_calibration, "_mapper_focal", lambda *a, **k: 2 * TRUE_FOCAL)
    result = focal_calibration.calibrate(pycolmap, db)
    assert result.focal is None and result.bundle_adjusted == 2 * TRUE_FOCAL
    assert _focal_in(db) == pytest.approx(1.4 * TRUE_FOCAL)  # left alone
    monkeypatch.setattr(focal_calibration, "_mapper_focal", lambda *a, **k: None)
    assert focal_calibration.calibrate(pycolmap, db) == focal_calibration.Calibration()
