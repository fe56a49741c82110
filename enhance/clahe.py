"""Contrast-limited adaptive histogram equalisation on the luminance channel only.

Zuiderveld, "Contrast limited adaptive histogram equalization", Graphics Gems IV, 1994, via
OpenCV's ``cv2.createCLAHE(clipLimit, tileGridSize)``. Colour images keep their hue and
saturation (see :mod:`lvio.enhance.color`): only the luminance is equalised.

:func:`clahe_base_luma` (the default chain's form) equalises a base layer instead: the image's
``box`` x ``box`` mean goes through CLAHE, and the detail (image minus base) is added back at unit
gain. The tiles' tone mapping (local brightness and contrast of regions) is the same, but the
fine structure and the sensor noise keep the slope the preceding tone curve gave them instead of
CLAHE's per-tile slope, and the tile histograms are not widened by the noise. Measurements in
:mod:`lvio.enhance.pipeline`.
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


def clahe_base_luma(lum: np.ndarray, clip: float = 1.0, tiles: int = 4, box: int = 5) -> np.ndarray:
    """CLAHE of the ``box`` x ``box`` mean of ``lum`` plus the detail ``lum - mean`` at unit gain
    (8-bit, saturated; ``box`` odd, 1 or less: plain :func:`clahe_luma`)."""
    k = int(box)
    if k <= 1:
        return clahe_luma(lum, clip, tiles)
    k |= 1  # odd: a centred window
    base = cv2.blur(lum, (k, k))
    out = clahe_luma(base, clip, tiles)
    # out + (lum - base): a pixel's detail is either positive or negative, so adding the positive
    # part and subtracting the negative one with 8-bit saturation gives the saturated sum exactly.
    return cv2.subtract(cv2.add(out, cv2.subtract(lum, base)), cv2.subtract(base, lum))
