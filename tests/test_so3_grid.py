"""SO(3) grids: sizes and uniformity."""

import pytest
import torch

from relpose_cli.geometry.rotations import random_rotations
from relpose_cli.geometry.so3_grid import healpix_grid, healpix_grid_size, super_fibonacci


def _nn_spread(R: torch.Tensor) -> float:
    """Coefficient of variation of nearest-neighbour (chordal) distances."""
    flat = R.double().reshape(-1, 9)
    d = torch.cdist(flat, flat)
    d.fill_diagonal_(float("inf"))
    nn = d.min(1).values
    return float(nn.std() / nn.mean())


@pytest.mark.parametrize("level,size", [(1, 576), (2, 4608), (3, 36864), (4, 294912)])
def test_healpix_sizes(level, size):
    assert healpix_grid_size(level) == size
    g = healpix_grid(level)
    assert g.shape == (size, 3, 3)
    # mean trace of Haar rotations is 0
    sub = g[:: max(1, size // 5000)].double()
    assert abs(float(sub.diagonal(dim1=-2, dim2=-1).sum(-1).mean())) < 0.05


def test_healpix_is_rotations_and_uniform():
    g = healpix_grid(2).double()
    assert torch.allclose(
        g @ g.transpose(-1, -2), torch.eye(3, dtype=g.dtype).expand_as(g), atol=1e-6
    )
    spread = _nn_spread(g)
    random_spread = _nn_spread(random_rotations(len(g), torch.Generator().manual_seed(0)))
    assert spread < 0.15 < random_spread


def test_super_fibonacci_uniform_any_size():
    for n in (100, 3000):
        f = super_fibonacci(n).double()
        assert f.shape == (n, 3, 3)
        assert abs(float(f.diagonal(dim1=-2, dim2=-1).sum(-1).mean())) < 0.05
    assert _nn_spread(super_fibonacci(3000)) < 0.15


def test_healpix_cache_matches_healpy(tmp_path, monkeypatch):
    from relpose_cli.geometry import so3_grid

    monkeypatch.setenv("RELPOSE_CACHE", str(tmp_path))
    so3_grid._healpix_grid_np.cache_clear()
    first = so3_grid._healpix_grid_np(1)  # computed with healpy, then cached
    assert (tmp_path / "so3_healpix_level1.npy").is_file()
    so3_grid._healpix_grid_np.cache_clear()
    again = so3_grid._healpix_grid_np(1)  # read back from the cache
    assert (again == first).all()
    assert (so3_grid._compute_healpix_grid(1) == first).all()
    so3_grid._healpix_grid_np.cache_clear()
