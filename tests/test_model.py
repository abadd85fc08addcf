"""The energy model: positional encoding layout, shapes, checkpoints, official-checkpoint loader."""

import math

import pytest
import torch

from relpose_cli.errors import RelposeError
from relpose_cli.geometry.rotations import random_rotations
from relpose_cli.model.energy import PositionalEncoding
from relpose_cli.model.relpose import opencv_to_official_rotation, tiny_model
from relpose_cli.model.weights import load_model, load_official, save_checkpoint

FLIP = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))


def test_positional_encoding_layout_is_entry_major_sin_then_cos():
    R = random_rotations(2, torch.Generator().manual_seed(1))
    pe = PositionalEncoding(8)(R)
    assert pe.shape == (2, 144)
    x = R.reshape(2, 9)
    for entry in (0, 4, 8):
        for k in (0, 3, 7):
            col = entry * 8 + k
            assert torch.allclose(pe[:, col], torch.sin(x[:, entry] * 2**k), atol=1e-6)
            assert torch.allclose(pe[:, 72 + col], torch.cos(x[:, entry] * 2**k), atol=1e-6)


def test_model_shapes_and_checkpoint_roundtrip(tmp_path):
    model = tiny_model(image_size=32)
    images = torch.randn(3, 3, 32, 32)
    with torch.no_grad():
        feats = model.encode(images)
        R = random_rotations(7)
        e = model.energies(feats[:2], feats[1:], R)
        e_per_pair = model.energies(feats[:2], feats[1:], R.expand(2, 7, 3, 3))
    assert feats.shape[0] == 3 and e.shape == (2, 7)
    assert torch.allclose(e, e_per_pair, atol=1e-5)
    path = save_checkpoint(model, tmp_path / "m.pt", meta={"note": "test"})
    again = load_model(path)
    with torch.no_grad():
        assert torch.allclose(again.energies(feats[:2], feats[1:], R), e, atol=1e-5)


def test_corrupt_and_mismatched_checkpoints_are_clear_errors(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(RelposeError, match="not a valid PyTorch file"):
        load_model(bad)
    with pytest.raises(RelposeError, match="not found"):
        load_model(tmp_path / "missing.pt")
    model = tiny_model()
    data = {
        "format": "relpose.checkpoint/1",
        "config": model.config.to_dict(),
        "state_dict": {k: v for k, v in model.state_dict().items() if "layers.5" not in k},
    }
    torch.save(data, tmp_path / "partial.pt")
    with pytest.raises(RelposeError, match="missing keys"):
        load_model(tmp_path / "partial.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(RelposeError, match="neither"):
        load_model(tmp_path / "other.pt")


def test_official_rotation_conversion_matches_co3d_row_convention():
    g = torch.Generator().manual_seed(3)
    R1_p3d, R2_p3d = random_rotations(2, g, torch.float64)
    # CO3D row-vector rotations -> OpenCV world-to-camera (DESIGN.md): R_cv = F Rᵀ
    R1_cv, R2_cv = FLIP @ R1_p3d.T, FLIP @ R2_p3d.T
    R_2_from_1 = R2_cv @ R1_cv.T
    expected = R1_p3d.T @ R2_p3d  # what the official network was trained on
    assert torch.allclose(opencv_to_official_rotation(R_2_from_1), expected, atol=1e-12)
    # sanity: a camera turned about the optical axis only -> identical in both conventions' angle
    assert math.isclose(
        float(torch.linalg.matrix_norm(opencv_to_official_rotation(torch.eye(3)) - torch.eye(3))),
        0.0,
    )


def _official_state_dict(layout: str) -> dict:
    pytest.importorskip("antialiased_cnns")
    import antialiased_cnns

    torch.manual_seed(0)
    net = antialiased_cnns.resnet50(pretrained=False, filter_size=4)
    fe = torch.nn.Sequential(*list(net.children())[:-1])
    state = {f"module.feature_extractor.{k}": v for k, v in fe.state_dict().items()}
    state["module.embed_feature.weight"] = torch.randn(256, 4096) * 0.01
    state["module.embed_feature.bias"] = torch.randn(256) * 0.01
    state["module.embed_query.weight"] = torch.randn(256, 144) * 0.1
    state["module.embed_query.bias"] = torch.randn(256) * 0.1
    names = ["1", "3", "5"] if layout == "v2" else ["1", "3", "4"]
    for n, (o, i) in zip(names, [(256, 256), (256, 256), (1, 256)], strict=True):
        state[f"module.layers.{n}.weight"] = torch.randn(o, i) * 0.1
        state[f"module.layers.{n}.bias"] = torch.randn(o) * 0.1
    state["module.embedding"] = 2.0 ** torch.arange(8, dtype=torch.float32)
    return state


def _reference_official_energy(state: dict, layout: str, f1, f2, R_official):
    """The official forward written out from the key layout (independent of our modules)."""
    s = {k.removeprefix("module."): v for k, v in state.items()}
    x = R_official.reshape(-1, 9, 1) * s["embedding"]
    pe = torch.cat([torch.sin(x.flatten(1)), torch.cos(x.flatten(1))], -1)
    h = torch.cat([f1, f2], -1) @ s["embed_feature.weight"].T + s["embed_feature.bias"]
    h = h + pe @ s["embed_query.weight"].T + s["embed_query.bias"]
    act = torch.nn.functional.leaky_relu
    h = act(h) @ s["layers.1.weight"].T + s["layers.1.bias"]
    h = act(h) @ s["layers.3.weight"].T + s["layers.3.bias"]
    if layout == "v2":
        h = act(h) @ s["layers.5.weight"].T + s["layers.5.bias"]
    else:
        h = h @ s["layers.4.weight"].T + s["layers.4.bias"]
    return h[:, 0]


@pytest.mark.parametrize("layout", ["v2", "v1"])
def test_official_loader_strict_both_layouts(tmp_path, layout):
    state = _official_state_dict(layout)
    torch.save({"state_dict": state}, tmp_path / "official.pth")
    model = load_model(tmp_path / "official.pth")
    assert model.config.head_layout == layout and model.config.rotation_input == "pytorch3d-row"
    f1, f2 = torch.randn(1, 2048), torch.randn(1, 2048)
    R = random_rotations(5, torch.Generator().manual_seed(0))
    with torch.no_grad():
        ours = model.energies(f1, f2, R)[0]
    ref = _reference_official_energy(state, layout, f1, f2, opencv_to_official_rotation(R))
    assert torch.allclose(ours, ref, atol=1e-4)
    broken = dict(state)
    broken.pop("module.embed_query.bias")
    with pytest.raises(RelposeError, match="missing keys"):
        load_official(broken)
