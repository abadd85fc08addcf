"""CO3D (Common Objects in 3D) sequences with ground-truth cameras, in our OpenCV convention.

Layout read (v1 and v2 releases), per category folder `<root>/<category>/`:
- `frame_annotations.jgz`: gzipped JSON list, one entry per frame: `sequence_name`,
  `frame_number`, `image.path` (relative to `<root>`), `image.size` = (H, W), `mask.path`
  (optional), `viewpoint.R` (3x3), `viewpoint.T` (3), `viewpoint.focal_length` (2),
  `viewpoint.principal_point` (2), `viewpoint.intrinsics_format`.
- `sequence_annotations.jgz`: gzipped JSON list: `sequence_name`, `category`,
  `viewpoint_quality_score`.
- split lists: v1 `set_lists.json` (`train_known`, `test_known`, `train_unseen`, ...) or v2
  `set_lists/set_lists_<subset>.json` (`train`, `val`, `test`); each a list of
  `[sequence_name, frame_number, image_path]`.

Conversions at this boundary (CO3D stores PyTorch3D cameras, row vectors, X_view = X @ R + T,
view axes +X left, +Y up, +Z forward):
- rotation/translation: R_cv = F @ Rᵀ, t_cv = F @ T with F = diag(-1, -1, 1), so that
  x_cam = R_cv @ X + t_cv in OpenCV axes (+X right, +Y down, +Z forward).
- intrinsics: NDC -> pixels. `ndc_norm_image_bounds`: each axis spans [-1, 1], the scale is
  half the image size per axis, (W/2, H/2). `ndc_isotropic`: the shorter side spans [-1, 1], the
  scale is min(W, H)/2 for both axes. Then f_px = f_ndc * scale and c_px = (W/2, H/2) - p_ndc *
  scale (the minus because NDC +X/+Y point left/up). Pixel coordinates have the top-left corner
  of the image at (0, 0), so the centre is (W/2, H/2), as in COLMAP.

`Sequence` and `SequenceDataset` are the dataset interface shared by evaluation and training;
other datasets (synthetic renders, photo folders) adapt to them.
"""

from __future__ import annotations

import gzip
import json
import math
from collections.abc import Sequence as SequenceOf
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from relpose_cli.data.images import make_crop, mask_box, read_image, read_mask
from relpose_cli.errors import RelposeError
from relpose_cli.log import logger

# The paper's split (Sec. 4.1): 10 held-out categories, the other 41 of CO3D's 51 are "seen".
UNSEEN_CATEGORIES = (
    "ball", "book", "couch", "frisbee", "hotdog", "kite", "remote", "sandwich", "skateboard",
    "suitcase",
)  # fmt: skip
SEEN_CATEGORIES = (
    "apple", "backpack", "banana", "baseballbat", "baseballglove", "bench", "bicycle", "bottle",
    "bowl", "broccoli", "cake", "car", "carrot", "cellphone", "chair", "cup", "donut", "hairdryer",
    "handbag", "hydrant", "keyboard", "laptop", "microwave", "motorcycle", "mouse", "orange",
    "parkingmeter", "pizza", "plant", "stopsign", "teddybear", "toaster", "toilet", "toybus",
    "toyplane", "toytrain", "toytruck", "tv", "umbrella", "vase", "wineglass",
)  # fmt: skip
ALL_CATEGORIES = tuple(sorted(SEEN_CATEGORIES + UNSEEN_CATEGORIES))

MIN_QUALITY = 0.5  # keep sequences with viewpoint_quality_score > this
F_P3D_TO_CV = np.diag([-1.0, -1.0, 1.0])
INTRINSICS_FORMATS = ("ndc_norm_image_bounds", "ndc_isotropic")
V1_SPLITS = {"train": "train_known", "test": "test_known"}


def category_group(category: str) -> str:
    """'seen', 'unseen' (the paper's 10 held-out categories) or 'other' (not a CO3D name)."""
    if category in UNSEEN_CATEGORIES:
        return "unseen"
    if category in SEEN_CATEGORIES:
        return "seen"
    return "other"


# ---------------------------------------------------------------------------------------------
# The shared dataset interface


@dataclass
class Sequence:
    """One object's video (or photo set) with ground-truth cameras.

    R: (V, 3, 3) R_cam_from_world (OpenCV); t: (V, 3); K: (V, 3, 3) pixels; sizes: (V, 2) int
    (width, height). image_paths: one per frame (names only for in-memory datasets).
    mask_paths: per frame a mask PNG or None; boxes: (V, 4) (x1, y1, x2, y2) pixels, or None.
    Crops use the box if given, else the mask's box, else the whole image.
    group overrides the seen/unseen group derived from the category name.
    """

    name: str
    category: str
    image_paths: list[Path]
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray
    sizes: np.ndarray
    mask_paths: list[Path | None] | None = None
    boxes: np.ndarray | None = None
    frame_numbers: list[int] = field(default_factory=list)
    group: str | None = None  # 'seen' / 'unseen' / ...; None = from the CO3D category name

    def __len__(self) -> int:
        return len(self.image_paths)


class SequenceDataset(Protocol):
    """What evaluation (and training) needs from a dataset."""

    name: str

    def sequences(self) -> list[Sequence]:
        """All sequences, in a stable order (sharding relies on it)."""
        ...

    def load_crops(self, seq: Sequence, indices: SequenceOf[int], size: int) -> np.ndarray:
        """Square object crops of frames `indices` -> (k, size, size, 3) uint8 RGB."""
        ...


def frame_image_and_box(seq: Sequence, index: int) -> tuple[np.ndarray, tuple | None]:
    """Read frame `index` of a file-backed sequence -> (image (H, W, 3) uint8, object box or None).

    Box priority: seq.boxes (a row of NaN: the whole image), then the mask (pixels > 0.4); None
    means the whole image.
    """
    path = seq.image_paths[index]
    image = read_image(path)
    box = None
    if seq.boxes is not None:
        row = np.asarray(seq.boxes[index], dtype=np.float64)
        box = tuple(float(v) for v in row) if np.all(np.isfinite(row)) else None
    elif seq.mask_paths is not None and seq.mask_paths[index] is not None:
        mpath = Path(seq.mask_paths[index])  # type: ignore[arg-type]
        if mpath.is_file():
            mask = read_mask(mpath)
            if mask.shape[:2] == image.shape[:2]:
                box = mask_box(mask)
            else:
                logger.warning("mask %s does not match image size; using the whole image", mpath)
    return image, box


def crop_frame(seq: Sequence, index: int, size: int) -> np.ndarray:
    """Read frame `index` of a file-backed sequence and cut its crop -> (size, size, 3) uint8."""
    image, box = frame_image_and_box(seq, index)
    crop, _ = make_crop(image, box, size, name=str(seq.image_paths[index]))
    return crop


# ---------------------------------------------------------------------------------------------
# Conventions


def pytorch3d_to_opencv(R: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PyTorch3D (R (..., 3, 3), T (..., 3)) -> OpenCV (R_cam_from_world, t): F Rᵀ, F T."""
    R = np.asarray(R, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    R_cv = F_P3D_TO_CV @ np.swapaxes(R, -1, -2)
    t_cv = T @ F_P3D_TO_CV  # F is diagonal, so T @ F == F @ T per row
    return R_cv, t_cv


def ndc_to_pixel_intrinsics(
    focal_length: SequenceOf[float],
    principal_point: SequenceOf[float],
    intrinsics_format: str,
    width: int,
    height: int,
) -> np.ndarray:
    """CO3D NDC focal length (2,) and principal point (2,) -> (3, 3) pixel K (see module doc)."""
    half = np.array([width / 2.0, height / 2.0])
    if intrinsics_format == "ndc_norm_image_bounds":
        scale = half
    elif intrinsics_format == "ndc_isotropic":
        scale = np.full(2, half.min())
    else:
        raise ValueError(f"unknown intrinsics_format {intrinsics_format!r}")
    f = np.asarray(focal_length, dtype=np.float64) * scale
    c = half - np.asarray(principal_point, dtype=np.float64) * scale
    return np.array([[f[0], 0.0, c[0]], [0.0, f[1], c[1]], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# Annotation parsing with errors that name the file and the field


def read_jgz(path: Path) -> list[dict[str, Any]]:
    """Read a gzipped JSON list of objects; RelposeError naming the file on any problem."""
    if not path.is_file():
        raise RelposeError(f"CO3D annotation file not found: {path}")
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, EOFError) as e:
        raise RelposeError(f"{path}: not a gzip file ({e})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RelposeError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, list) or not all(isinstance(d, dict) for d in data):
        raise RelposeError(f"{path}: expected a JSON list of objects")
    return data


def _get(entry: dict[str, Any], dotted: str, where: str) -> Any:
    value: Any = entry
    for key in dotted.split("."):
        if not isinstance(value, dict) or key not in value:
            raise RelposeError(f"{where}: missing field '{dotted}'")
        value = value[key]
    return value


def _floats(value: Any, shape: tuple[int, ...], dotted: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise RelposeError(f"{where}: field '{dotted}' must be numbers of shape {shape}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise RelposeError(
            f"{where}: field '{dotted}' must be finite numbers of shape {shape}, got {value!r}"
        )
    return arr


@dataclass
class _Frame:
    sequence: str
    number: int
    image: str
    mask: str | None
    width: int
    height: int
    R: np.ndarray
    t: np.ndarray
    K: np.ndarray


def parse_frame(entry: dict[str, Any], where: str) -> _Frame:
    """One `frame_annotations` entry -> a frame in OpenCV convention with pixel intrinsics."""
    seq = _get(entry, "sequence_name", where)
    number = _get(entry, "frame_number", where)
    if not isinstance(number, int):
        raise RelposeError(f"{where}: field 'frame_number' must be an integer, got {number!r}")
    where = f"{where} (sequence {seq}, frame {number})"
    image = _get(entry, "image.path", where)
    if not isinstance(image, str):
        raise RelposeError(f"{where}: field 'image.path' must be a string")
    h, w = (int(v) for v in _floats(_get(entry, "image.size", where), (2,), "image.size", where))
    if h < 1 or w < 1:
        raise RelposeError(f"{where}: field 'image.size' must be positive (H, W)")
    mask_entry = entry.get("mask")
    mask = mask_entry.get("path") if isinstance(mask_entry, dict) else None
    R = _floats(_get(entry, "viewpoint.R", where), (3, 3), "viewpoint.R", where)
    T = _floats(_get(entry, "viewpoint.T", where), (3,), "viewpoint.T", where)
    if abs(np.linalg.det(R) - 1.0) > 1e-3 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
        raise RelposeError(f"{where}: field 'viewpoint.R' is not a rotation matrix")
    focal = _floats(
        _get(entry, "viewpoint.focal_length", where), (2,), "viewpoint.focal_length", where
    )
    pp = _floats(
        _get(entry, "viewpoint.principal_point", where), (2,), "viewpoint.principal_point", where
    )
    fmt = entry["viewpoint"].get("intrinsics_format", "ndc_norm_image_bounds")
    if fmt not in INTRINSICS_FORMATS:
        raise RelposeError(
            f"{where}: field 'viewpoint.intrinsics_format' is {fmt!r}; "
            f"expected one of {', '.join(INTRINSICS_FORMATS)}"
        )
    R_cv, t_cv = pytorch3d_to_opencv(R, T)
    K = ndc_to_pixel_intrinsics(focal, pp, fmt, w, h)
    return _Frame(str(seq), number, image, mask, w, h, R_cv, t_cv, K)


def _read_set_list(cat_dir: Path, split: str, subset: str | None) -> set[tuple[str, int]] | None:
    """Frames (sequence_name, frame_number) of `split`, or None for split 'all'."""
    if split == "all":
        return None
    v2_dir = cat_dir / "set_lists"
    v1_file = cat_dir / "set_lists.json"
    if v2_dir.is_dir() and (subset is not None or not v1_file.is_file()):
        files = sorted(v2_dir.glob("set_lists_*.json"))
        names = [f.stem[len("set_lists_") :] for f in files]
        if subset is None:
            if not names:
                raise RelposeError(f"{v2_dir}: no set_lists_<subset>.json files")
            subset = "fewview_dev" if "fewview_dev" in names else names[0]
        path = v2_dir / f"set_lists_{subset}.json"
        if not path.is_file():
            raise RelposeError(
                f"{path} not found; subsets here: {', '.join(names) or 'none'}"
            )
        key = split
    elif v1_file.is_file():
        path, key = v1_file, V1_SPLITS.get(split, split)
    else:
        raise RelposeError(
            f"{cat_dir}: no set_lists.json (v1) or set_lists/ (v2); use --split all for all frames"
        )
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RelposeError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise RelposeError(f"{path}: expected a JSON object of split lists")
    if key not in data:
        raise RelposeError(f"{path}: no split '{key}' (has {', '.join(sorted(data)) or 'none'})")
    out: set[tuple[str, int]] = set()
    for k, item in enumerate(data[key]):
        if not isinstance(item, list) or len(item) < 2 or not isinstance(item[1], int):
            raise RelposeError(
                f"{path}: field '{key}[{k}]' must be [sequence_name, frame_number, image_path]"
            )
        out.add((str(item[0]), item[1]))
    return out


# ---------------------------------------------------------------------------------------------
# The dataset


class Co3dDataset:
    """CO3D sequences of some categories and one split, quality-filtered, in OpenCV convention.

    root: the CO3D folder holding one folder per category. categories: None = every category
    folder that has a `frame_annotations.jgz`. split: 'train' / 'test' (v1: train_known /
    test_known; v2: the subset's train / test), any raw split key ('test_unseen', 'val'), or
    'all' (every annotated frame). subset: the v2 set list (default fewview_dev if present).
    Frames are sorted by frame number. `stats` counts what was dropped and why.
    """

    name = "co3d"

    def __init__(
        self,
        root: str | Path,
        categories: SequenceOf[str] | None = None,
        split: str = "test",
        subset: str | None = None,
        min_quality: float = MIN_QUALITY,
    ) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise RelposeError(f"CO3D root not found: {self.root}")
        available = sorted(
            p.name for p in self.root.iterdir() if (p / "frame_annotations.jgz").is_file()
        )
        if categories is None or len(categories) == 0:
            if not available:
                raise RelposeError(
                    f"{self.root}: no category folders with frame_annotations.jgz found"
                )
            categories = available
        missing = [c for c in categories if c not in available]
        if missing:
            raise RelposeError(
                f"category not found under {self.root}: {', '.join(missing)} "
                f"(available: {', '.join(available) or 'none'})"
            )
        self.categories = list(categories)
        self.split, self.subset, self.min_quality = split, subset, min_quality
        self.stats = {"low_quality": 0, "not_in_split": 0, "sequences": 0}
        self._sequences: list[Sequence] = []
        for cat in self.categories:
            self._sequences.extend(self._load_category(cat))
        self.stats["sequences"] = len(self._sequences)

    def _load_category(self, category: str) -> list[Sequence]:
        cat_dir = self.root / category
        seq_file = cat_dir / "sequence_annotations.jgz"
        frame_file = cat_dir / "frame_annotations.jgz"
        good: set[str] = set()
        for k, entry in enumerate(read_jgz(seq_file)):
            where = f"{seq_file}: entry {k}"
            name = str(_get(entry, "sequence_name", where))
            score = entry.get("viewpoint_quality_score")
            if score is not None and not isinstance(score, int | float):
                raise RelposeError(f"{where}: field 'viewpoint_quality_score' must be a number")
            if score is not None and math.isfinite(score) and score > self.min_quality:
                good.add(name)
            else:
                self.stats["low_quality"] += 1
        wanted = _read_set_list(cat_dir, self.split, self.subset)
        frames: dict[str, list[_Frame]] = {}
        for k, entry in enumerate(read_jgz(frame_file)):
            fr = parse_frame(entry, f"{frame_file}: entry {k}")
            if fr.sequence not in good:
                continue
            if wanted is not None and (fr.sequence, fr.number) not in wanted:
                continue
            frames.setdefault(fr.sequence, []).append(fr)
        if wanted is not None:
            in_split = {s for s, _ in wanted}
            self.stats["not_in_split"] += len(good - in_split)
        out = []
        for name in sorted(frames):
            fs = sorted(frames[name], key=lambda f: f.number)
            out.append(
                Sequence(
                    name=name,
                    category=category,
                    image_paths=[self.root / f.image for f in fs],
                    R=np.stack([f.R for f in fs]),
                    t=np.stack([f.t for f in fs]),
                    K=np.stack([f.K for f in fs]),
                    sizes=np.array([[f.width, f.height] for f in fs], dtype=np.int64),
                    mask_paths=[self.root / f.mask if f.mask else None for f in fs],
                    frame_numbers=[f.number for f in fs],
                )
            )
        logger.info("co3d %s: %d sequences (split %s)", category, len(out), self.split)
        return out

    def sequences(self) -> list[Sequence]:
        return list(self._sequences)

    def load_crops(self, seq: Sequence, indices: SequenceOf[int], size: int) -> np.ndarray:
        return np.stack([crop_frame(seq, int(i), size) for i in indices])
