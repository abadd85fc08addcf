"""Still-background test (turntable vs walk-around), on synthetic photos with known backgrounds."""

import numpy as np
from PIL import Image

from relpose_cli.data.background import (
    background_correlation,
    border_correlation,
    may_stand_still,
    still_background,
)

BOX = (40.0, 40.0, 88.0, 88.0)  # the object's box in every 128-px photo


def _photos(folder, still: bool, n: int = 4, rows: slice = slice(40, 88),
            cols: slice = slice(40, 88)) -> list:
    """n photos of a random wall (still, or shifted a photo) with a random object over
    [rows, cols], new in every photo (it turns)."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    wall = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)
    paths = []
    for k in range(n):
        img = wall.copy() if still else np.roll(wall, 23 * (k + 1), axis=1)
        obj = img[rows, cols]
        obj[:] = rng.integers(0, 255, obj.shape, dtype=np.uint8)
        paths.append(folder / f"{k}.png")
        Image.fromarray(img).save(paths[-1])
    return paths


def test_a_still_background_is_told_from_a_moving_one(tmp_path):
    sizes, boxes = [(128, 128)] * 4, [BOX] * 4
    still, moving = _photos(tmp_path / "still", True), _photos(tmp_path / "moving", False)
    assert background_correlation(still, sizes, boxes) > 0.99
    assert abs(background_correlation(moving, sizes, boxes)) < 0.3
    assert still_background(still, sizes, boxes)
    assert not still_background(moving, sizes, boxes)


def test_no_common_background_says_nothing(tmp_path):
    paths = _photos(tmp_path, True, 2)
    whole = (0.0, 0.0, 128.0, 128.0)
    assert background_correlation(paths, [(128, 128)] * 2, [whole, whole]) is None
    assert not still_background(paths, [(128, 128)] * 2, [whole, whole])


def test_keypoints_on_the_object_only_on_a_still_background(tmp_path):
    from relpose_cli.data.folder import keypoint_region, load_photo_set

    for still in (True, False):
        root = tmp_path / str(still)
        _photos(root / "images", still)
        (root / "masks").mkdir()
        mask = np.zeros((128, 128), np.uint8)
        mask[40:88, 40:88] = 255
        for k in range(4):
            Image.fromarray(mask).save(root / "masks" / f"{k}.png")
        ps = load_photo_set(root)
        boxes, masks = keypoint_region(ps)
        if still:
            assert masks is not None and [m.name for m in masks] == [f"{k}.png" for k in range(4)]
            assert boxes is not None and len(boxes) == 4
        else:  # a walk around: the whole photos
            assert boxes is None and masks is None


def test_border_strips_tell_a_walk_around_without_boxes(tmp_path):
    """The border strips need no box: a moving wall moves in all four; a still room shows in
    the one strip left beside an object that fills the rest of the photo."""
    moving = _photos(tmp_path / "moving", False)
    assert border_correlation(moving) < 0.3 and not may_stand_still(moving)
    big = _photos(tmp_path / "big", True, rows=slice(16, 128), cols=slice(0, 128))
    assert border_correlation(big) > 0.99 and may_stand_still(big)
    assert not still_background(big, [(128, 128)] * 4, None)  # the whole photos say "moving"
