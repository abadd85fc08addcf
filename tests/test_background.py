"""Still-background test (turntable vs walk-around), on synthetic photos with known backgrounds."""

import numpy as np
from PIL import Image

from relpose_cli.data.background import background_correlation, still_background

BOX = (40.0, 40.0, 88.0, 88.0)  # the object's box in every 128-px photo


def _photos(folder, still: bool, n: int = 4) -> list:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    wall = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)
    paths = []
    for k in range(n):
        img = wall.copy() if still else np.roll(wall, 23 * (k + 1), axis=1)
        img[40:88, 40:88] = rng.integers(0, 255, (48, 48, 3), dtype=np.uint8)  # the object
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
