"""Luminance in, luminance out: how every enhancer treats gray and colour images.

Every method in :mod:`lvio.enhance` is a tone operator on one 8-bit luminance channel. This
module converts the caller's image to that channel and back:

- dtype: ``uint8`` (0..255) or floating point in [0, 1] (quantised to 8 bit for the operator and
  returned as ``float32``). Other dtypes are an error.
- gray (HxW or HxWx1): operated on directly.
- colour (HxWx3, OpenCV's BGR order): ``space="v"`` uses HSV value V = max(B, G, R) and scales
  the three channels by V'/V, which keeps hue and saturation exactly (the brightest channel becomes
  V'); ``space="lab"`` replaces CIELAB L and keeps a, b (needs BGR order).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import cv2
import numpy as np

from lvio.errors import DataError

Space = Literal["v", "lab"]
LumaOp = Callable[[np.ndarray], np.ndarray]


def to_u8(img: np.ndarray) -> tuple[np.ndarray, bool]:
    """(uint8 image, was_float). Floats are read as [0, 1], clipped and rounded."""
    a = np.asarray(img)
    if a.dtype == np.uint8:
        return a, False
    if np.issubdtype(a.dtype, np.floating):
        a = np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=0.0)
        return cv2.convertScaleAbs(np.clip(a, 0.0, 1.0).astype(np.float32), alpha=255.0), True
    raise DataError(f"unsupported image dtype {a.dtype}", "enhance", "pass uint8 (0-255) or float (0-1) images")


def from_u8(img: np.ndarray, as_float: bool) -> np.ndarray:
    return img.astype(np.float32) * np.float32(1.0 / 255.0) if as_float else img


def _check_shape(a: np.ndarray) -> None:
    if a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (1, 3)):
        if a.shape[0] < 1 or a.shape[1] < 1:
            raise DataError(f"empty image {a.shape}", "enhance")
        return
    raise DataError(f"image shape {a.shape} is neither HxW nor HxWx3", "enhance", "pass gray or 3-channel BGR images")


def luminance(img: np.ndarray, space: Space = "v") -> np.ndarray:
    """8-bit luminance of a gray or BGR image (V = max channel, or Lab L scaled to 0..255)."""
    a, _ = to_u8(img)
    _check_shape(a)
    if a.ndim == 2:
        return a
    if a.shape[2] == 1:
        return a[:, :, 0]
    if space == "lab":
        return cv2.cvtColor(a, cv2.COLOR_BGR2Lab)[:, :, 0]
    return cv2.max(cv2.max(a[:, :, 0], a[:, :, 1]), a[:, :, 2])


def apply_on_luminance(img: np.ndarray, op: LumaOp, space: Space = "v") -> np.ndarray:
    """Run the uint8 luminance operator ``op`` and restore the caller's layout and dtype."""
    a, was_float = to_u8(img)
    _check_shape(a)
    if a.ndim == 2:
        return from_u8(op(a), was_float)
    if a.shape[2] == 1:
        return from_u8(op(a[:, :, 0])[:, :, None], was_float)
    if space == "lab":
        lab = cv2.cvtColor(a, cv2.COLOR_BGR2Lab)
        lab[:, :, 0] = op(np.ascontiguousarray(lab[:, :, 0]))
        return from_u8(cv2.cvtColor(lab, cv2.COLOR_Lab2BGR), was_float)
    v = cv2.max(cv2.max(a[:, :, 0], a[:, :, 1]), a[:, :, 2])
    v_out = op(v)
    # gain = V'/V; where V == 0 the pixel is black: give it gray V' (no hue to keep).
    gain = v_out.astype(np.float32) / np.maximum(v, 1).astype(np.float32)
    out = cv2.convertScaleAbs(a.astype(np.float32) * gain[:, :, None])
    black = v == 0
    if black.any():
        out[black] = v_out[black][:, None]
    return from_u8(out, was_float)
