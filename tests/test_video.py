"""Frames of a video: spread over the clip, the sharpest of each stretch, rotation applied."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from relpose_cli.cli.app import app
from relpose_cli.data.folder import load_photo_set
from relpose_cli.data.video import (
    default_frames_dir,
    extract_frames,
    frame_name,
    frames_folder,
    is_video,
    pick_frames,
)
from relpose_cli.errors import RelposeError

SAMPLE = Path(__file__).resolve().parents[1] / "sample_images" / "mug" / "images"
N, STRETCH = 6, 5  # six stretches of five frames


def _views() -> list[np.ndarray]:
    """Six of the mug's 320 x 240 photos, BGR."""
    return [cv2.imread(str(p)) for p in sorted(SAMPLE.iterdir())[:N]]


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> tuple[Path, list[int]]:
    """A 30-frame clip: per stretch one sharp view at a seeded position, four blurred copies
    of it around it (motion-like blur) -> (path, the sharp frames' indices)."""
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (320, 240))
    assert writer.isOpened()
    sharp = []
    kernel = np.zeros((1, 15), np.float32)
    kernel[0, :] = 1 / 15  # horizontal motion blur
    for k, view in enumerate(_views()):
        at = int(rng.integers(STRETCH))
        sharp.append(k * STRETCH + at)
        for j in range(STRETCH):
            writer.write(view if j == at else cv2.filter2D(view, -1, kernel))
    writer.release()
    return path, sharp


def test_the_sharpest_frame_of_each_stretch_is_picked(clip, tmp_path):
    path, sharp = clip
    assert is_video(path) and not is_video(SAMPLE) and not is_video(tmp_path / "none.mp4")
    out = tmp_path / "frames"
    paths = extract_frames(path, N, out)
    assert paths == [out / frame_name(i) for i in sharp]
    assert [p.name for p in paths][0].startswith("frame_0000") and paths[0].suffix == ".jpg"
    for p, view in zip(paths, _views(), strict=True):  # the frames as the clip shows them
        frame = cv2.imread(str(p))
        assert frame.shape == (240, 320, 3) and np.abs(frame.astype(int) - view).mean() < 8
    ps = load_photo_set(out)  # an ordinary photo folder
    assert ps.names == [p.name for p in paths]
    folder = frames_folder(path, N, None, tmp_path / "run" / "cams.json")
    assert folder == tmp_path / "run" / "clip_frames"
    assert sorted(p.name for p in folder.iterdir()) == ps.names


def test_fewer_frames_spread_over_the_whole_clip(clip, tmp_path):
    path, sharp = clip
    paths = extract_frames(path, 3, tmp_path)
    idx = [int(p.stem.split("_")[1]) for p in paths]
    assert [i // 10 for i in idx] == [0, 1, 2]  # one from each third
    assert all(i in sharp for i in idx)
    # a second extraction into the same folder leaves only its own frames there
    extract_frames(path, 4, tmp_path)
    assert len(list(tmp_path.glob("frame_*.jpg"))) == 4


def test_a_video_given_as_a_photo_folder_says_what_to_do(clip):
    path, _ = clip
    with pytest.raises(RelposeError, match="is a video: take its frames first"):
        load_photo_set(path)


def test_pick_frames_splits_evenly():
    scores = [0, 5, 1, 1, 9, 2, 3, 3, 3, 0]
    assert pick_frames(scores, 3) == [1, 4, 6]
    assert pick_frames(scores, 10) == list(range(10))


def test_rotation_metadata_is_applied(tmp_path):
    av = pytest.importorskip("av")
    view = cv2.cvtColor(_views()[0], cv2.COLOR_BGR2RGB)
    path = tmp_path / "portrait.mp4"
    with av.open(str(path), "w") as out:
        stream = out.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = 320, 240, "yuv420p"
        stream.bit_rate = 4_000_000
        if not hasattr(stream, "set_display_rotation"):
            pytest.skip("this PyAV cannot write a display matrix")
        stream.set_display_rotation(90)  # counter-clockwise, as a phone held upright tags it
        for _ in range(4):
            for packet in stream.encode(av.VideoFrame.from_ndarray(view, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    paths = extract_frames(path, 3, tmp_path / "frames")
    frame = np.asarray(Image.open(paths[0]).convert("RGB"))
    assert frame.shape == (320, 240, 3)  # portrait
    turned = np.rot90(view, 1)  # 90 degrees counter-clockwise
    assert np.abs(frame.astype(int) - turned).mean() < 10


def test_bad_input_is_one_clear_error(clip, tmp_path):
    path, _ = clip
    with pytest.raises(RelposeError, match="at least 3"):
        extract_frames(path, 2, tmp_path)
    with pytest.raises(RelposeError, match="has 30 frames; cannot take 31"):
        extract_frames(path, 31, tmp_path)
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"not a video at all" * 10)
    with pytest.raises(RelposeError, match="cannot read video"):
        extract_frames(broken, 3, tmp_path)
    with pytest.raises(RelposeError, match="video not found"):
        extract_frames(tmp_path / "missing.mp4", 3, tmp_path)
    (tmp_path / "file").write_text("x")
    with pytest.raises(RelposeError, match="not a folder"):
        extract_frames(path, 3, tmp_path / "file")
    assert not list(tmp_path.glob("frame_*"))
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / "holiday.jpg").write_bytes(b"x")
    with pytest.raises(RelposeError, match="holds other photos"):
        extract_frames(path, 3, mixed)
    assert default_frames_dir(path, tmp_path / "out" / "cams.json") == (
        tmp_path / "out" / "clip_frames")


def test_solve_a_video(clip, tmp_path):
    path, sharp = clip
    out = tmp_path / "out" / "cams.json"
    out.parent.mkdir()
    res = CliRunner().invoke(app, ["solve", str(path), "--frames", "6", "--out", str(out), "-q",
                              "--geometry", "off"])
    assert res.exit_code == 0, res.output
    frames = sorted(p.name for p in (tmp_path / "out" / "clip_frames").iterdir())
    assert frames == [f"frame_{i:06d}.jpg" for i in sharp]
    doc = json.loads(out.read_text())
    assert [im["name"] for im in doc["images"]] == frames
    assert doc["format"] == "relpose.cameras/2"
    assert {im["translation"] for im in doc["images"]} == {"object-facing"}
    # the same frames given as a folder, with the same options, give the same cameras
    again = tmp_path / "folder.json"
    res = CliRunner().invoke(app, ["solve", str(tmp_path / "out" / "clip_frames"), "--out",
                                   str(again), "-q", "--geometry", "off"])
    assert res.exit_code == 0, res.output
    folder_doc = json.loads(again.read_text())
    assert [im["R_cam_from_world"] for im in folder_doc["images"]] == [
        im["R_cam_from_world"] for im in doc["images"]]
    res = CliRunner().invoke(app, ["solve", str(path), "--out", str(out), "-q"])
    assert res.exit_code == 2 and "--frames" in res.output
