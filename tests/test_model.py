"""The energy model: positional encoding layout, shapes, checkpoints, official-checkpoint loader."""

import math
from pathlib import Path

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


class OfficialRelPose(torch.nn.Module):
    """The official RelPose module class re-created from its published layout, for fixtures.

    Every tensor of its state dict has the official name, shape and dtype: the antialiased
    ResNet-50 trunk as `feature_extractor` (children up to the average pool), `embed_feature`
    Linear(4096, 256), `embed_query` Linear(144, 256), `layers` (v1: LeakyReLU, Linear,
    LeakyReLU, Linear, Linear(1); v2, the current release, adds a LeakyReLU before the last
    Linear) and the buffer `embedding` = (2 ** arange(8)).reshape(1, 1, -1), int64.
    Its forward is the official one: logits of query rotations in the row-vector CO3D frame.
    """

    def __init__(self, layout: str) -> None:
        super().__init__()
        import antialiased_cnns

        net = antialiased_cnns.resnet50(pretrained=False)
        self.feature_extractor = torch.nn.Sequential(*list(net.children())[:-1])
        self.register_buffer("embedding", (2 ** torch.arange(8)).reshape(1, 1, -1))
        self.embed_feature = torch.nn.Linear(2048 * 2, 256)
        self.embed_query = torch.nn.Linear(8 * 2 * 9, 256)
        layers = [torch.nn.LeakyReLU(), torch.nn.Linear(256, 256),
                  torch.nn.LeakyReLU(), torch.nn.Linear(256, 256)]
        if layout == "v2":
            layers.append(torch.nn.LeakyReLU())
        layers.append(torch.nn.Linear(256, 1))
        self.layers = torch.nn.Sequential(*layers)

    def forward(self, images1, images2, queries):
        """images (B, 3, 224, 224), queries (B, Q, 3, 3) -> logits (B, Q)."""
        f = torch.cat([self.feature_extractor(images1), self.feature_extractor(images2)], 1)
        x = queries.reshape(queries.shape[0], -1, 9)
        embed = (x[..., None] * self.embedding).view(*x.shape[:-1], -1)
        pe = torch.cat((embed.sin(), embed.cos()), dim=-1)
        out = self.layers(self.embed_feature(f.reshape(len(f), -1)).unsqueeze(1)
                          + self.embed_query(pe))
        return out.reshape(len(f), -1)


def _official_checkpoint(tmp_path, layout: str, wrap: bool = True):
    """(module, path) of a checkpoint saved the way the official trainer saves one."""
    pytest.importorskip("antialiased_cnns")
    torch.manual_seed(0)
    net = OfficialRelPose(layout).eval()
    with torch.no_grad():  # random heads give energies that vary over rotations
        for lin in [net.embed_feature, net.embed_query, *net.layers[1::2]]:
            lin.weight.normal_(0, 0.1 if lin is not net.embed_feature else 0.01)
    state = (torch.nn.DataParallel(net) if wrap else net).state_dict()
    path = tmp_path / f"ckpt_{layout}.pth"
    torch.save({"state_dict": state, "iteration": 1000, "epoch": 3, "elapsed": 12.5}, path)
    return net, path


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


@pytest.mark.parametrize("layout,wrap", [("v2", True), ("v1", True), ("v2", False)])
def test_official_checkpoint_loads_and_matches_its_own_forward(tmp_path, layout, wrap):
    net, path = _official_checkpoint(tmp_path, layout, wrap)
    state = torch.load(path, weights_only=True)["state_dict"]
    key = "module.embedding" if wrap else "embedding"
    assert state[key].shape == (1, 1, 8) and state[key].dtype == torch.int64
    model = load_model(path)
    assert model.config.head_layout == layout and model.config.rotation_input == "pytorch3d-row"
    images = torch.randn(2, 3, 224, 224, generator=torch.Generator().manual_seed(1))
    # 300 second cameras in CO3D's row-vector PyTorch3D form, the first at the identity; the
    # official query is R1ᵀ R2, ours the OpenCV R_2_from_1 = R2_cv R1_cvᵀ with R_cv = F Rᵀ.
    R2 = random_rotations(300, torch.Generator().manual_seed(2))
    R1 = torch.eye(3, dtype=R2.dtype).expand_as(R2)
    R_2_from_1 = (FLIP.to(R2) @ R2.transpose(-1, -2)) @ (FLIP.to(R2) @ R1.transpose(-1, -2)).mT
    with torch.no_grad():
        ref = net(images[:1], images[1:], (R1.mT @ R2).float()[None])[0]
        feats = model.encode(images)
        ours = model.energies(feats[:1], feats[1:], R_2_from_1.float())[0]
    corr = torch.corrcoef(torch.stack([ours.double(), ref.double()]))[0, 1]
    assert ref.std() > 1e-3 and corr > 0.999
    assert torch.allclose(ours, ref, atol=1e-4, rtol=1e-4)
    # and both equal the official forward written out from the saved tensors alone
    written = _reference_official_energy(state, layout, feats[:1], feats[1:],
                                         (R1.mT @ R2).float())
    assert torch.allclose(ours, written, atol=1e-4, rtol=1e-4)


def test_official_bare_state_dict_and_float_bases_load(tmp_path):
    net, _ = _official_checkpoint(tmp_path, "v2", wrap=False)
    state = net.state_dict()
    torch.save(state, tmp_path / "bare.pth")
    assert load_model(tmp_path / "bare.pth").config.head_layout == "v2"
    state["embedding"] = 2.0 ** torch.arange(8, dtype=torch.float32)  # the flat float form
    model = load_official(state)
    assert torch.equal(model.head.encoding.embedding, 2.0 ** torch.arange(8.0))


def test_official_checkpoint_errors_are_one_line(tmp_path):
    net, _ = _official_checkpoint(tmp_path, "v2", wrap=False)
    state = net.state_dict()
    broken = dict(state)
    broken.pop("embed_query.bias")
    with pytest.raises(RelposeError, match="missing keys"):
        load_official(broken)
    with pytest.raises(RelposeError, match="embedding has shape"):
        load_official({**state, "embedding": torch.ones(2, 8)})
    with pytest.raises(RelposeError, match="embedding"):
        load_official({k: v for k, v in state.items() if k != "embedding"})


def test_official_checkpoint_through_the_cli(tmp_path):
    """`relpose pairwise --weights` on an official checkpoint scores rotations as its forward."""
    import json

    import numpy as np
    from typer.testing import CliRunner

    from relpose_cli.cli.app import app
    from relpose_cli.data.images import make_crop, read_image, to_tensor

    net, path = _official_checkpoint(tmp_path, "v1")
    a, b = sorted((Path(__file__).parent.parent / "sample_images" / "mug" / "images").glob("*"))[:2]
    R2 = random_rotations(300, torch.Generator().manual_seed(3))  # CO3D row-vector, R1 = I
    R_2_from_1 = FLIP.to(R2) @ R2.transpose(-1, -2) @ FLIP.to(R2)
    np.save(tmp_path / "r.npy", R_2_from_1.numpy())
    out = tmp_path / "out.json"
    res = CliRunner().invoke(app, ["pairwise", str(a), str(b), "--weights", str(path),
                                   "--samples", "500", "--box", "whole",
                                   "--rotations", str(tmp_path / "r.npy"),
                                   "--json", str(out)])
    assert res.exit_code == 0, res.output
    ours = torch.tensor([r["energy"] for r in json.loads(out.read_text())["rotations"]])
    images = to_tensor([make_crop(read_image(p), None, 224)[0] for p in (a, b)])
    with torch.no_grad():
        ref = net(images[:1], images[1:], R2.float()[None])[0]
    assert torch.corrcoef(torch.stack([ours.double(), ref.double()]))[0, 1] > 0.999
