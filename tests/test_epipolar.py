"""The epipolar energy on rendered pairs with known rotations and ideal descriptors."""

import math

import numpy as np
import pytest
import torch

from relpose_cli.geometry.rotations import axis_angle_to_matrix, rotation_angle
from relpose_cli.geometry.so3_grid import healpix_grid
from relpose_cli.model.epipolar import epipolar_energy, object_distance, segment_points
from relpose_cli.synthetic.correspondences import backproject
from relpose_cli.synthetic.render import Camera, Lights, get_renderer

SIZE, CELLS, FOCAL = 160, 20, 2.5  # crop px, descriptor cells per side, normalised focal


def _camera(R: np.ndarray) -> Camera:
    """Object-facing camera: x_cam = R X + (0, 0, d), the crop's focal FOCAL in [-1, 1] units."""
    d = object_distance(FOCAL)
    f = FOCAL * SIZE / 2
    return Camera(R, np.array([0.0, 0.0, d]), f, f, SIZE / 2, SIZE / 2, SIZE, SIZE)


def _ideal_descriptors(obj, cam: Camera, anchors: np.ndarray) -> torch.Tensor:
    """(1, K, CELLS, CELLS): each cell describes the 3D surface point it sees (RBF codes)."""
    try:
        _, _, depth = get_renderer().render(obj, cam, Lights(np.array([[0.0, 0, 1]]),
                                                               np.ones((1, 3))), with_depth=True)
    except Exception as e:  # noqa: BLE001 - no headless GL on this machine
        pytest.skip(f"no renderer: {e}")
    step = SIZE // CELLS
    c = (np.arange(CELLS) + 0.5) * step
    uu, vv = np.meshgrid(c, c)
    pix = np.stack([uu.ravel(), vv.ravel()], 1)
    X = backproject(depth, cam, pix)
    on = np.isfinite(X).all(1)
    code = np.exp(-((X[:, None] - anchors[None]) ** 2).sum(-1) / 0.1)
    code = np.where(on[:, None], code, 0.0)
    code /= np.maximum(np.linalg.norm(code, axis=1, keepdims=True), 1e-9)
    return torch.from_numpy(code.T.reshape(1, -1, CELLS, CELLS)).float()


# At 90° the energy of even ideal descriptors is nearly flat (truth 0.204, one rotation 31° away
# 0.206 on the level-2 grid, 16 samples): half the cells are hidden in the other view and the
# rest slide along long segments. That is a finding about the term, recorded in its module.
@pytest.mark.parametrize("baseline", [30.0, 150.0])
def test_energy_peaks_at_the_true_rotation(baseline):
    from relpose_cli.synthetic.procedural import build

    obj = build("mug", 1)
    rng = np.random.default_rng(0)
    anchors = rng.normal(size=(96, 3)) * 0.5
    R_i = axis_angle_to_matrix(torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64))
    step = axis_angle_to_matrix(torch.nn.functional.normalize(
        torch.tensor([0.2, 1.0, 0.1], dtype=torch.float64), dim=0) * math.radians(baseline))
    R_j = step @ R_i
    d_i = _ideal_descriptors(obj, _camera(R_i.numpy()), anchors)
    d_j = _ideal_descriptors(obj, _camera(R_j.numpy()), anchors)
    R_true = (R_j @ R_i.T).float()
    grid = healpix_grid(1).float()
    E = epipolar_energy(d_i, d_j, torch.cat([R_true[None], grid]), FOCAL)[0]
    err = rotation_angle(grid.double() @ R_true.double().T) * 180 / math.pi
    assert math.degrees(float(rotation_angle(R_true.double()))) == pytest.approx(baseline,
                                                                                  abs=1e-3)
    assert E[0] > E[1:][err > 30].max()  # the truth beats every rotation 30° or more away
    # and on average the energy falls with the distance from the truth
    axes = torch.nn.functional.normalize(torch.randn(16, 3, generator=torch.Generator()
                                                     .manual_seed(1), dtype=torch.float64), dim=1)
    means = [float(epipolar_energy(d_i, d_j, (axis_angle_to_matrix(axes * math.radians(deg))
                                              @ R_true.double()).float(), FOCAL)[0].mean())
             for deg in (5.0, 15.0, 30.0)]
    assert float(E[0]) > means[0] > means[1] > means[2]


def test_segments_are_points_of_the_true_match_and_shapes():
    R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.4, 0.0]]))
    p, valid = segment_points(R, 5, FOCAL, samples=6)
    assert p.shape == (2, 25, 6, 2) and valid.shape == (2, 25, 6)
    # identity: every sample of a cell's segment projects back onto the cell itself
    from relpose_cli.model.warp import cell_centres

    centres = cell_centres(5)
    hit = valid[0].any(-1)
    assert torch.allclose(p[0][hit], centres[hit][:, None].expand(-1, 6, -1), atol=1e-5)
    # corner cells of a 5 x 5 grid see past the bounding sphere (filling 1/1.15 of the crop)
    assert not hit[0] and hit[12]
    desc = torch.nn.functional.normalize(torch.randn(3, 16, 5, 5), dim=1)
    assert epipolar_energy(desc, desc, R, FOCAL).shape == (3, 2)
