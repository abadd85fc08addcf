"""COLMAP baseline through pycolmap: SIFT features, exhaustive matching, incremental mapping.

As in the paper (Sec. 4.2), images that COLMAP cannot register, or every image when mapping
fails, get the identity rotation. The paper used SuperPoint + SuperGlue features; pycolmap ships
SIFT only, so this baseline is the classical one (expect it to be weaker at small N).

DROID-SLAM, the paper's other baseline, is left out: it needs CUDA kernels and its own weights.
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from relpose_cli.log import logger


def rotations_from_registered(
    names: Sequence[str], registered: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (N, 3, 3) for `names` (identity if unregistered) and the (N,) registered mask."""
    R = np.tile(np.eye(3), (len(names), 1, 1))
    ok = np.zeros(len(names), dtype=bool)
    for k, name in enumerate(names):
        if name in registered:
            R[k] = registered[name]
            ok[k] = True
    return R, ok


def _largest_reconstruction(maps: dict) -> dict[str, np.ndarray]:
    """{image name: R_cam_from_world (3, 3)} of the reconstruction that registered most images."""
    best: dict[str, np.ndarray] = {}
    for rec in maps.values():
        posed = {
            img.name: np.asarray(img.cam_from_world().rotation.matrix(), dtype=np.float64)
            for img in rec.images.values()
            if img.has_pose
        }
        if len(posed) > len(best):
            best = posed
    return best


def run_colmap(image_dir: Path, work_dir: Path, names: Sequence[str], seed: int = 0,
               mapper: str = "incremental") -> dict[str, np.ndarray]:
    """Run SIFT + exhaustive matching + COLMAP's incremental (or "global") mapper on `names` in
    image_dir, with pycolmap's defaults otherwise.

    -> {name: R_cam_from_world} of the largest model; {} when nothing could be reconstructed.
    """
    return run_colmap_mappers(image_dir, work_dir, names, seed, (mapper,))[mapper]


def run_colmap_mappers(image_dir: Path, work_dir: Path, names: Sequence[str], seed: int = 0,
                       mappers: Sequence[str] = ("incremental", "global"),
                       max_image_size: int | None = None, mask_dir: Path | None = None,
                       ) -> dict[str, dict[str, np.ndarray]]:
    """`run_colmap` for several mappers on one extraction and matching: {mapper: registered}.

    max_image_size: SIFT's cap on the long side (pycolmap's default, 3200, when None);
    mask_dir: COLMAP mask files (<image name>.png, white = keep features), as a user passes
    them. RANSAC is seeded with `seed` (its default draws a new seed per run)."""
    import pycolmap

    db = work_dir / "database.db"
    reader = pycolmap.ImageReaderOptions()
    if mask_dir is not None:
        reader.mask_path = str(mask_dir)
    extraction = pycolmap.FeatureExtractionOptions()
    if max_image_size is not None:
        extraction.max_image_size = max_image_size
    verification = verification_options(seed)
    try:
        pycolmap.extract_features(
            db, image_dir, image_names=list(names),
            camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
            extraction_options=extraction, device=pycolmap.Device.cpu,
        )
        pycolmap.match_exhaustive(db, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    except Exception as e:  # COLMAP failures count as "nothing registered", like the paper
        logger.warning("COLMAP failed: %s", e)
        return {m: {} for m in mappers}
    return map_database(db, image_dir, work_dir, mappers, seed)


def verification_options(seed: int = 0):
    """COLMAP's default two-view verification, RANSAC seeded with `seed` (and COLMAP's global
    random seed set to it)."""
    import pycolmap

    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = seed
    pycolmap.set_random_seed(seed)
    return verification


def map_database(db: Path, image_dir: Path, work_dir: Path,
                 mappers: Sequence[str] = ("incremental", "global"), seed: int = 0,
                 ) -> dict[str, dict[str, np.ndarray]]:
    """COLMAP's mappers (`run_colmap_mappers`' options) on a matched and verified database:
    {mapper: {name: R_cam_from_world} of its largest model}, {} where it fails."""
    import pycolmap

    out: dict[str, dict[str, np.ndarray]] = {}
    for mapper in mappers:
        sparse = work_dir / f"sparse-{mapper}"
        sparse.mkdir(parents=True, exist_ok=True)
        try:
            if mapper == "global":
                options = pycolmap.GlobalPipelineOptions()
                options.random_seed = seed
                maps = pycolmap.global_mapping(db, image_dir, sparse, options=options)
            else:
                options = pycolmap.IncrementalPipelineOptions()
                options.random_seed = seed
                options.num_threads = 1
                maps = pycolmap.incremental_mapping(db, image_dir, sparse, options=options)
        except Exception as e:  # noqa: BLE001
            logger.warning("COLMAP %s mapper failed: %s", mapper, e)
            maps = {}
        out[mapper] = _largest_reconstruction(maps)
    return out


def colmap_rotations(
    crops: np.ndarray, paths: Sequence[Path] | None = None, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (N, 3, 3) R_cam_from_world and (N,) registered mask for one image set.

    Uses the source images when every path exists (full resolution, better for SIFT), else the
    (N, S, S, 3) uint8 crops written to a temporary folder.
    """
    with tempfile.TemporaryDirectory(prefix="relpose-colmap-") as tmp:
        tmp_path = Path(tmp)
        image_dir = tmp_path / "images"
        image_dir.mkdir()
        names = [f"{k:03d}.png" for k in range(len(crops))]
        use_paths = paths is not None and all(Path(p).is_file() for p in paths)
        for k, name in enumerate(names):
            if use_paths:
                src = Path(paths[k])  # type: ignore[index]
                names[k] = f"{k:03d}{src.suffix.lower()}"
                (image_dir / names[k]).symlink_to(src.resolve())
            else:
                Image.fromarray(crops[k]).save(image_dir / name)
        registered = run_colmap(image_dir, tmp_path, names, seed)
        R, ok = rotations_from_registered(names, registered)
    logger.info("COLMAP registered %d of %d images", int(ok.sum()), len(ok))
    return R, ok
