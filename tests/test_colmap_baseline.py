"""COLMAP baseline: unregistered images become the identity rotation (as in the paper)."""

from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from relpose_cli.eval import colmap_baseline as cb
from relpose_cli.eval.estimators import model_estimator
from relpose_cli.eval.evaluate import Views


def test_unregistered_are_identity():
    R = Rotation.random(2, random_state=0).as_matrix()
    out, ok = cb.rotations_from_registered(["a", "b", "c"], {"a": R[0], "c": R[1]})
    assert ok.tolist() == [True, False, True]
    assert np.allclose(out[0], R[0]) and np.allclose(out[1], np.eye(3))
    assert np.allclose(out[2], R[1])


def _fake_image(name, R, posed=True):
    rot = SimpleNamespace(matrix=lambda: R)
    return SimpleNamespace(name=name, has_pose=posed,
                           cam_from_world=lambda: SimpleNamespace(rotation=rot))


def test_largest_reconstruction_wins():
    R = Rotation.random(3, random_state=1).as_matrix()
    small = SimpleNamespace(images={1: _fake_image("a", R[0])})
    big = SimpleNamespace(images={1: _fake_image("b", R[1]), 2: _fake_image("c", R[2]),
                                  3: _fake_image("d", R[0], posed=False)})
    best = cb._largest_reconstruction({0: small, 1: big})
    assert set(best) == {"b", "c"} and np.allclose(best["c"], R[2])


def test_featureless_images_end_to_end_give_identity():
    """Real pycolmap run: blank images have no SIFT features, nothing registers."""
    crops = np.full((4, 64, 64, 3), 128, np.uint8)
    R, ok = cb.colmap_rotations(crops)
    assert not ok.any() and np.allclose(R, np.eye(3))
    R2 = model_estimator(None)(Views(crops), "colmap")
    assert np.allclose(R2, np.eye(3))
