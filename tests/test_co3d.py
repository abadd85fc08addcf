"""CO3D loader on a tiny fixture in the real file format (generated images, masks, cameras)."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from relpose_cli.data.co3d import (
    SEEN_CATEGORIES,
    UNSEEN_CATEGORIES,
    Co3dDataset,
    ndc_to_pixel_intrinsics,
    pytorch3d_to_opencv,
)
from relpose_cli.errors import RelposeError

W, H = 48, 32  # non-square on purpose: image.size is stored as (H, W)


def _p3d_camera(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A PyTorch3D camera (row vectors) looking at the origin from ~3 units away."""
    R = Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix()
    T = np.array([rng.normal() * 0.1, rng.normal() * 0.1, 3.0])
    return R, T


def write_tiny_co3d(
    root: Path,
    categories: dict[str, list[tuple[str, int, float]]] | None = None,
    version: int = 1,
    fmt: str = "ndc_norm_image_bounds",
    masks: bool = True,
    seed: int = 0,
) -> dict:
    """Write a CO3D-format dataset: {category: [(sequence, n_frames, quality), ...]}.

    Even frames go to the test split, odd frames to train. Returns the raw PyTorch3D cameras
    {(category, sequence, frame_number): (R, T, focal, principal_point)}.
    """
    rng = np.random.default_rng(seed)
    categories = categories or {"hydrant": [("seq_a", 6, 0.9), ("seq_b", 5, 0.8)],
                                "book": [("seq_c", 4, 0.7), ("seq_bad", 6, 0.2)]}
    cams = {}
    for cat, seqs in categories.items():
        cdir = root / cat
        cdir.mkdir(parents=True)
        frames, seq_ann, split = [], [], {"train": [], "test": []}
        for name, n_frames, quality in seqs:
            seq_ann.append({"sequence_name": name, "category": cat,
                            "viewpoint_quality_score": quality})
            (cdir / name / "images").mkdir(parents=True)
            (cdir / name / "masks").mkdir(parents=True)
            for f in range(n_frames):
                number = 1 + 10 * f
                img_rel = f"{cat}/{name}/images/frame{number:06d}.jpg"
                mask_rel = f"{cat}/{name}/masks/frame{number:06d}.png"
                img = np.full((H, W, 3), 40, np.uint8)
                x0, y0 = 5 + f, 4 + (f % 3)
                img[y0 : y0 + 12, x0 : x0 + 20] = (200, 60 + 20 * f, 30)
                Image.fromarray(img).save(root / img_rel)
                if masks:
                    m = np.zeros((H, W), np.uint8)
                    m[y0 : y0 + 12, x0 : x0 + 20] = 255
                    Image.fromarray(m).save(root / mask_rel)
                R, T = _p3d_camera(rng)
                focal = rng.uniform(1.5, 2.5, 2)
                pp = rng.uniform(-0.1, 0.1, 2)
                cams[(cat, name, number)] = (R, T, focal, pp)
                frames.append({
                    "sequence_name": name, "frame_number": number, "frame_timestamp": f * 0.1,
                    "image": {"path": img_rel, "size": [H, W]},
                    "mask": {"path": mask_rel, "mass": 240.0} if masks else None,
                    "depth": None,
                    "viewpoint": {"R": R.tolist(), "T": T.tolist(),
                                  "focal_length": focal.tolist(),
                                  "principal_point": pp.tolist(), "intrinsics_format": fmt},
                    "meta": {},
                })
                split["test" if f % 2 == 0 else "train"].append([name, number, img_rel])
        with gzip.open(cdir / "frame_annotations.jgz", "wt") as fh:
            json.dump(frames, fh)
        with gzip.open(cdir / "sequence_annotations.jgz", "wt") as fh:
            json.dump(seq_ann, fh)
        if version == 1:
            v1 = {"train_known": split["train"], "test_known": split["test"],
                  "train_unseen": [], "test_unseen": []}
            (cdir / "set_lists.json").write_text(json.dumps(v1))
        else:
            (cdir / "set_lists").mkdir()
            v2 = {"train": split["train"], "val": [], "test": split["test"]}
            (cdir / "set_lists" / "set_lists_fewview_dev.json").write_text(json.dumps(v2))
    return cams


def _project_p3d(X, R, T, focal, pp, fmt, w, h):
    """Project a world point the PyTorch3D way: NDC then screen pixels (independent formula)."""
    Xv = X @ R + T  # row-vector convention
    ndc = focal * Xv[:2] / Xv[2] + pp
    if fmt == "ndc_norm_image_bounds":
        scale = np.array([w / 2, h / 2])
    else:
        scale = np.full(2, min(w, h) / 2)
    # NDC +X points left and +Y up; pixels grow right and down from the top-left corner.
    return np.array([w / 2, h / 2]) - ndc * scale


@pytest.mark.parametrize("fmt", ["ndc_norm_image_bounds", "ndc_isotropic"])
def test_projection_agrees_both_ways(fmt):
    rng = np.random.default_rng(1)
    for _ in range(20):
        R, T = _p3d_camera(rng)
        focal, pp = rng.uniform(1, 3, 2), rng.uniform(-0.2, 0.2, 2)
        X = rng.normal(size=3) * 0.5
        R_cv, t_cv = pytorch3d_to_opencv(R, T)
        K = ndc_to_pixel_intrinsics(focal, pp, fmt, W, H)
        assert np.allclose(R_cv @ R_cv.T, np.eye(3)) and np.linalg.det(R_cv) > 0
        x = K @ (R_cv @ X + t_cv)
        assert x[2] > 0  # in front of the OpenCV camera
        assert np.allclose(x[:2] / x[2], _project_p3d(X, R, T, focal, pp, fmt, W, H), atol=1e-9)


def test_intrinsics_by_hand():
    K = ndc_to_pixel_intrinsics([2.0, 2.0], [0.0, 0.0], "ndc_norm_image_bounds", 200, 100)
    assert np.allclose(K, [[200, 0, 100], [0, 100, 50], [0, 0, 1]])
    K = ndc_to_pixel_intrinsics([2.0, 2.0], [0.1, -0.1], "ndc_isotropic", 200, 100)
    assert np.allclose(K, [[100, 0, 95], [0, 100, 55], [0, 0, 1]])


@pytest.mark.parametrize("version", [1, 2])
def test_load_fixture(tmp_path, version):
    cams = write_tiny_co3d(tmp_path, version=version)
    ds = Co3dDataset(tmp_path, split="test")
    seqs = {s.name: s for s in ds.sequences()}
    assert set(seqs) == {"seq_a", "seq_b", "seq_c"}  # seq_bad: quality 0.2 <= 0.5
    assert ds.stats["low_quality"] == 1
    a = seqs["seq_a"]
    assert a.category == "hydrant" and len(a) == 3 and a.frame_numbers == [1, 21, 41]
    assert a.sizes.tolist() == [[W, H]] * 3
    R, T, focal, pp = cams[("hydrant", "seq_a", 21)]
    R_cv, t_cv = pytorch3d_to_opencv(R, T)
    assert np.allclose(a.R[1], R_cv) and np.allclose(a.t[1], t_cv)
    assert np.allclose(a.K[1], ndc_to_pixel_intrinsics(focal, pp, "ndc_norm_image_bounds", W, H))
    crops = ds.load_crops(a, [0, 2], 16)
    assert crops.shape == (2, 16, 16, 3) and crops.dtype == np.uint8
    # The mask's box frames the orange square, so the crop centre is orange, not background.
    assert crops[0, 8, 8, 0] > 150
    train = Co3dDataset(tmp_path, categories=["hydrant"], split="train")
    assert [len(s) for s in train.sequences()] == [3, 2]


def test_missing_mask_uses_whole_image(tmp_path):
    write_tiny_co3d(tmp_path, {"ball": [("s", 3, 0.9)]}, masks=False)
    ds = Co3dDataset(tmp_path, split="all")
    seq = ds.sequences()[0]
    assert len(seq) == 3 and seq.mask_paths == [None] * 3
    crop = ds.load_crops(seq, [0], 24)[0]
    # whole image letter-boxed: the top rows of the square are black padding
    assert crop[0].max() == 0 and crop[12].max() > 0


def test_bad_input_messages(tmp_path):
    with pytest.raises(RelposeError, match="root not found"):
        Co3dDataset(tmp_path / "nope")
    write_tiny_co3d(tmp_path)
    with pytest.raises(RelposeError, match="category not found.*teddybear"):
        Co3dDataset(tmp_path, categories=["teddybear"])
    # malformed: a frame without viewpoint.R -> the message names file and field
    fa = tmp_path / "book" / "frame_annotations.jgz"
    with gzip.open(fa, "rt") as fh:
        frames = json.load(fh)
    del frames[2]["viewpoint"]["R"]
    with gzip.open(fa, "wt") as fh:
        json.dump(frames, fh)
    with pytest.raises(RelposeError, match=r"frame_annotations\.jgz.*'viewpoint\.R'"):
        Co3dDataset(tmp_path, categories=["book"])
    fa.write_text("not gzip")
    with pytest.raises(RelposeError, match="frame_annotations.jgz: not a gzip file"):
        Co3dDataset(tmp_path, categories=["book"])
    with pytest.raises(RelposeError, match="no split 'test_nope'"):
        Co3dDataset(tmp_path, categories=["hydrant"], split="test_nope")


def test_paper_category_split():
    assert len(SEEN_CATEGORIES) == 41 and len(UNSEEN_CATEGORIES) == 10
    assert not set(SEEN_CATEGORIES) & set(UNSEEN_CATEGORIES)
