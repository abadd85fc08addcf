"""Learned front ends for the geometry: features of a photo, matches of a pair.

A front end is one module here with a `load(conf) -> Frontend`; it is named in
`SolveOptions.frontend` by its conf, the way hloc names its confs ("xfeat+lighterglue"), and
imported only when a reconstruction calls on it (`learned_geometry`), so a set that COLMAP's
SIFT registers in full never imports it, nor torch's matchers. This module itself imports
neither torch nor numpy-heavy code: `options.py` validates the name from it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Protocol

OFF = "off"


@dataclass(frozen=True)
class FrontendConf:
    """module: the file in this package; max_keypoints: features a photo; resize_max: the long
    side (px) the photo is read at, at most (the SIFT path's MAX_IMAGE_SIZE); min_conf: the
    matcher's confidence threshold."""

    module: str
    max_keypoints: int = 2048
    resize_max: int = 1000
    min_conf: float = 0.1
    extra: dict[str, Any] = field(default_factory=dict)


# LighterGlue took 0.48 s a pair at 2,048 points and 1.60 s at 4,096 on the 2-core machine
# (issue #47): 2,048 keeps matching the pairs of an unregistered photo near SIFT's time.
CONFS: dict[str, FrontendConf] = {
    "xfeat+lighterglue": FrontendConf("xfeat", max_keypoints=2048),
    "xfeat+lighterglue-1024": FrontendConf("xfeat", max_keypoints=1024),  # for the bench
}
DEFAULT = "xfeat+lighterglue"


@dataclass
class Features:
    """A photo's features. keypoints: (K, 2) float64 in the pixels of the image they were
    taken from, COLMAP's convention (the top-left corner at 0, a pixel's centre at +0.5);
    size: that image's (w, h); data: what the front end's matcher needs (descriptors, ...)."""

    keypoints: Any
    size: tuple[int, int]
    data: Any = None


class Frontend(Protocol):
    """What a front end module's `load` returns."""

    def input_size(self, w: int, h: int) -> tuple[int, int]:
        """The (w, h) a (w, h) photo is read at (its long side at most resize_max)."""

    def features(self, image) -> Features:
        """Features of one photo: image (H, W) uint8 grey, at `input_size`."""

    def match(self, a: Features, b: Features):
        """(M, 2) int64 indices into a's and b's keypoints of the pair's matches."""

    def similarity(self, a: Features, b: Features) -> float:
        """A cheap score of how much two photos share (for the pairs' shortlist)."""


def load(name: str) -> Frontend:
    """The front end of conf `name`, its weights read from the installed package. Raises
    whatever the module raises (ImportError, OSError, RuntimeError): the caller warns."""
    conf = CONFS[name]
    module = importlib.import_module(f"{__name__}.{conf.module}")
    return module.load(conf)
