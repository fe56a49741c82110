"""Contrast-limited adaptive histogram equalisation on the luminance channel only.

Zuiderveld, "Contrast limited adaptive histogram equalization", Graphics Gems IV, 1994, via
OpenCV's ``cv2.createCLAHE(clipLimit, tileGridSize)``. Colour images keep their hue and
saturation (see :mod:`lvio.enhance.color`): only the luminance is equalised.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np
from lvio.enhance.color import Space, apply_on_luminance

_local = threading.local()


def clahe_op(clip: float = 2.0, tiles: int = 8) -> cv2.CLAHE:
    """A cached CLAHE object per thread and (clip, tiles)."""
    cache = _local.__dict__.setdefault("cache", {})
    key = (float(clip), int(tiles))
    if key not in cache:
        cache[key] = cv2.createCLAHE(clipLimit=float(clip), tileGridSize=(int(tiles), int(tiles)))
    return cache[key]


def clahe_luma(lum: np.ndarray, clip: float = 2.0, tiles: int = 8) -> np.ndarray:
    return clahe_op(clip, tiles).apply(lum)


def clahe(img: np.ndarray, clip: float = 2.0, tiles: int = 8, space: Space = "v") -> np.ndarray:
    """CLAHE on the luminance of a gray or BGR image (uint8 or float in [0, 1])."""
    return apply_on_luminance(img, lambda v: clahe_luma(v, clip, tiles), space)
