"""Stride-8 descriptors: hypercolumn and head shapes, match targets, the contrastive loss."""

import torch

from relpose_cli.model.backbone import EfficientNetLite0
from relpose_cli.model.descriptors import (
    TAP_CHANNELS,
    DescriptorHead,
    cell_targets,
    hypercolumn,
    info_nce,
    match_accuracy,
)


def test_hypercolumn_and_head_shapes():
    net = EfficientNetLite0(pretrained=False).eval()
    with torch.no_grad():
        x = hypercolumn(net, torch.randn(2, 3, 64, 64))
        d = DescriptorHead(dim=16)(x)
    assert x.shape == (2, TAP_CHANNELS, 8, 8)
    assert d.shape == (2, 16, 8, 8)
    assert torch.allclose(d.norm(dim=1), torch.ones(2, 8, 8), atol=1e-5)


def test_cell_targets_take_the_cell_a_pixel_falls_in():
    pix_i = torch.tensor([[4.5, 4.5], [12.5, 4.5], [60.0, 70.0]], dtype=torch.float64)
    pix_j = torch.tensor([[7.9, 8.1], [-3.0, 4.0], [0.0, 0.0]], dtype=torch.float64)
    visible = torch.tensor([True, True, False])
    src, dst = cell_targets(pix_i, pix_j, visible, cells=8)
    assert src.tolist() == [0, 1] and dst.tolist() == [8, 0]  # (row 1, col 0); clamped


def test_info_nce_prefers_the_true_matches_and_trains():
    g = torch.Generator().manual_seed(0)
    a = torch.nn.functional.normalize(torch.randn(8, 4, 4, generator=g), dim=0)
    perm = torch.randperm(16, generator=g)
    b = a.flatten(1)[:, perm.argsort()].reshape(8, 4, 4)  # cell perm[k] of b is cell k of a
    src = torch.arange(16)
    dst = perm
    scale = torch.tensor(10.0)
    true_loss = info_nce(a, b, src, dst, scale)
    wrong_loss = info_nce(a, b, src, dst.roll(1), scale)
    assert true_loss < wrong_loss
    assert match_accuracy(a, b, src, dst, cells=4, tolerance=0).all()
    # a head learns to map two noisy views of one code book onto each other
    head = DescriptorHead(in_channels=8, hidden=16, dim=8)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    xa = a[None] + 0.3 * torch.randn(1, 8, 4, 4, generator=g)
    xb = b[None] + 0.3 * torch.randn(1, 8, 4, 4, generator=g)
    losses = []
    for _ in range(60):
        da, db = head(xa)[0], head(xb)[0]
        loss = info_nce(da, db, src, dst, head.log_scale.exp())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
