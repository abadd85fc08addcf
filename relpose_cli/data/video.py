"""Frames of a video as a photo set: N frames spread evenly over the clip, each the sharpest.

`extract_frames(video, n, out_dir)` reads every frame of the clip once (any container OpenCV's
FFmpeg backend reads), scores its sharpness as the variance of the Laplacian of a grey copy
SHARPNESS_SIDE px on the long side (motion blur and defocus lower it), splits the clip into n
equal stretches of frames and keeps the sharpest frame of each (the first on ties), then reads
the clip a second time to write those frames as JPEGs `frame_<index>.jpg` (the 0-based frame
index, six digits) into `out_dir`, each atomically. The phone's rotation metadata (the MP4/MOV
display matrix) is applied: OpenCV >= 4.5 rotates the frames itself (`CAP_PROP_ORIENTATION_AUTO`,
on by default; set here explicitly), so a portrait clip gives portrait frames. Frames of an
earlier extraction into the same folder that are not picked again are removed, so the folder
holds exactly this clip's frames; a folder holding other photos is refused (they would join
the photo set). The frames carry no EXIF, so the focal comes from the geometry
or the default field of view. nerfstudio's `ns-process-data video` does the same job.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from relpose_cli.errors import RelposeError
from relpose_cli.io import atomic_path
from relpose_cli.log import logger

if TYPE_CHECKING:  # OpenCV is imported where a video is read, not by every command's start-up
    import cv2

VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".ts",
                  ".mts", ".m2ts", ".3gp", ".wmv", ".flv")
MIN_FRAMES = 3
SHARPNESS_SIDE = 480  # long side of the grey copy the sharpness is measured on
JPEG_QUALITY = 95
FRAME_NAME = re.compile(r"^frame_\d{6,}\.jpg$")


def is_video(path: str | Path) -> bool:
    """True for a file whose suffix is a video container's (`VIDEO_SUFFIXES`): `relpose solve`
    takes its frames (`extract_frames`) instead of a folder of photos."""
    p = Path(path)
    return p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES


def frame_name(index: int) -> str:
    """The file name of frame `index` (0-based): frame_000123.jpg."""
    return f"frame_{index:06d}.jpg"


def default_frames_dir(video: str | Path, out: str | Path) -> Path:
    """Where a clip's frames go without --frames-dir: `<clip stem>_frames/` beside `out`."""
    return Path(out).parent / f"{Path(video).stem}_frames"


def sharpness(frame: np.ndarray) -> float:
    """Variance of the Laplacian of a (H, W, 3) BGR frame's grey copy SHARPNESS_SIDE px on the
    long side (higher: sharper)."""
    import cv2

    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    h, w = grey.shape
    f = SHARPNESS_SIDE / max(h, w)
    if f < 1:
        grey = cv2.resize(grey, (max(1, round(w * f)), max(1, round(h * f))),
                          interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def _open(video: Path) -> cv2.VideoCapture:
    import cv2

    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        cap.release()
        raise RelposeError(f"cannot read video {video}: OpenCV cannot open it")
    cap.set(cv2.CAP_PROP_ORIENTATION_AUTO, 1)  # the phone's rotation metadata, applied
    return cap


def frame_scores(video: str | Path) -> list[float]:
    """The sharpness of every frame of the clip, in order (one decoding pass)."""
    video = Path(video)
    if not video.is_file():
        raise RelposeError(f"video not found: {video}")
    cap = _open(video)
    scores = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            scores.append(sharpness(frame))
    finally:
        cap.release()
    if not scores:
        raise RelposeError(f"cannot read video {video}: no frame could be decoded")
    return scores


def pick_frames(scores: list[float], n: int) -> list[int]:
    """The sharpest frame index of each of n equal stretches of len(scores) frames."""
    bounds = [math.floor(k * len(scores) / n) for k in range(n + 1)]
    return [a + int(np.argmax(scores[a:b])) for a, b in zip(bounds[:-1], bounds[1:],
                                                            strict=True)]


def _check_frames_dir(out_dir: Path) -> None:
    """The frames folder becomes the photo set: it must hold no photos but earlier frames."""
    from relpose_cli.data.images import image_suffixes

    if not out_dir.is_dir():
        return
    others = sorted(p.name for p in out_dir.iterdir() if p.suffix.lower() in image_suffixes()
                    and not FRAME_NAME.match(p.name))
    if others:
        raise RelposeError(f"frames folder {out_dir} holds other photos ({', '.join(others[:3])}"
                           f"{' ...' if len(others) > 3 else ''}); give an empty folder")


def extract_frames(video: str | Path, n: int, out_dir: str | Path) -> list[Path]:
    """Write n frames of `video` spread evenly over it, each the sharpest of its stretch, as
    JPEGs `frame_<index>.jpg` in `out_dir` (created if missing); returns their paths in frame
    order. RelposeError for an unreadable video, n < 3 or n above its frame count."""
    import cv2

    video, out_dir = Path(video), Path(out_dir)
    if n < MIN_FRAMES:
        raise RelposeError(f"--frames must be at least {MIN_FRAMES}, got {n}")
    if out_dir.exists() and not out_dir.is_dir():
        raise RelposeError(f"frames folder {out_dir} exists and is not a folder")
    _check_frames_dir(out_dir)
    scores = frame_scores(video)
    if n > len(scores):
        raise RelposeError(f"{video.name} has {len(scores)} frames; cannot take {n}")
    picked = pick_frames(scores, n)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RelposeError(f"cannot create frames folder {out_dir}: {e.strerror}") from None
    wanted = set(picked)
    paths: list[Path] = []
    cap = _open(video)
    try:
        index = 0
        while len(paths) < n and cap.grab():
            if index in wanted:
                ok, frame = cap.retrieve()
                ok, data = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                if not ok:
                    raise RelposeError(f"cannot encode frame {index} of {video.name}")
                target = out_dir / frame_name(index)
                with atomic_path(target) as tmp:
                    tmp.write_bytes(data.tobytes())
                paths.append(target)
            index += 1
    finally:
        cap.release()
    if len(paths) < n:
        raise RelposeError(f"cannot read video {video}: it ended early on the second reading")
    for old in out_dir.iterdir():  # frames of an earlier extraction not picked this time
        if FRAME_NAME.match(old.name) and old not in paths:
            old.unlink()
    logger.info("%d of %d frames of %s written to %s", n, len(scores), video.name, out_dir)
    return paths


def frames_folder(video: str | Path, n: int, frames_dir: str | Path | None,
                  out: str | Path) -> Path:
    """What `relpose solve clip.mp4 --frames N [--frames-dir DIR] --out cams.json` reads: the
    clip's N frames extracted into DIR (default `default_frames_dir`), as a photo folder."""
    folder = Path(frames_dir) if frames_dir is not None else default_frames_dir(video, out)
    extract_frames(video, n, folder)
    return folder
