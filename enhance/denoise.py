"""Motion-adaptive recursive temporal denoise of the enhanced luminance (the default's last stage).

A first-order recursive (IIR) filter per pixel whose gain opens where the frame changes
(Brailean, Kleihorst, Efstratiadis, Katsaggelos, Lagendijk, "Noise reduction filters for dynamic
image sequences: a review", Proc. IEEE 83(9), 1995, sec. III-B, motion-adaptive recursive filters):

    y_t = y_{t-1} + kappa (x_t - y_{t-1}),
    kappa = w + (1 - w) clip((|x_t - y_{t-1}| - k sigma) / (k sigma), 0, 1)

``w`` is the newest frame's weight where nothing moves (noise variance x w / (2 - w)); a change
larger than ``k`` sigma (sigma: the frame's noise, Immerkaer's estimate) is taken as motion and the
gain ramps to 1 at ``2 k`` sigma, so edges that move are taken from the newest frame (no ghost).

Why temporal and not spatial: on the simulator's dark stretch (input mean ~5/255, noise ~3.4
levels) every spatial filter measured (Gaussian 0.8-1.5 px, bilateral, median 3x3, guided,
non-local means) *lowered* LK tracking success (70.9 -> 40-71 %, plain Shi-Tomasi, 500 corners):
low-passed noise forms blobs that the corner detector takes for corners and that do not persist to
the next frame. Averaging over time removes noise without creating spatially correlated structure
(70.8 -> 84.9 %, same detector; spatial/temporal filters before the tone curve measured 81.6 %).

Run after the tone curve, where the 8-bit levels are spread out (before it, a level-5 image
quantises the filtered values back to the noise's scale). Skipped when the estimated noise is
below ``min_noise`` levels (a clean frame gains nothing and could only ghost).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from lvio.enhance.gamma import noise_sigma


@dataclass
class TemporalDenoiseConfig:
    """``weight``: newest frame's weight where static (1: off); ``motion_k``: a change beyond this
    many noise sigmas counts as motion; ``min_noise``: 8-bit levels below which the stage is skipped."""

    weight: float = 0.5
    motion_k: float = 3.0
    min_noise: float = 8.0


@dataclass
class DenoiseState:
    """What the temporal stage saw (health data)."""

    noise: float  # estimated noise of the frame entering the stage (8-bit levels)
    applied: bool  # False: first frame, noise below min_noise, or weight 1
    static_fraction: float = 0.0  # fraction of pixels averaged with the history (kappa < 1)


def gain_lut(sigma: float, cfg: TemporalDenoiseConfig) -> np.ndarray:
    """uint8 LUT: |x_t - y_{t-1}| (8-bit levels) -> 255 kappa (the newest frame's weight)."""
    w = float(np.clip(cfg.weight, 0.0, 1.0))
    ks = max(cfg.motion_k * sigma, 1e-3)
    d = np.arange(256, dtype=np.float64)
    kappa = w + (1.0 - w) * np.clip((d - ks) / ks, 0.0, 1.0)
    return np.round(255.0 * kappa).astype(np.uint8)


def temporal_denoise(
    x: np.ndarray, prev: np.ndarray | None, cfg: TemporalDenoiseConfig, sigma: float | None = None
) -> tuple[np.ndarray, np.ndarray, DenoiseState]:
    """One step of the recursive filter on 8-bit luminance ``x`` with the 8-bit history ``prev`` (or
    None). Returns (output, new history = output, state). ``sigma``: the noise (estimated if None).

    All 8-bit OpenCV calls (absdiff, a 256-entry gain LUT, two scaled multiplies): ~2 ms CPU per
    1280x720 frame (``lvio bench enhance``, default_denoised); rounding adds < 0.3 levels RMS, far
    below the >= ``min_noise`` it removes.
    """
    sigma = noise_sigma(x) if sigma is None else float(sigma)
    if prev is None or prev.shape != x.shape or prev.dtype != np.uint8 or cfg.weight >= 1.0 or sigma < cfg.min_noise:
        return x, x, DenoiseState(sigma, False)
    diff = cv2.absdiff(x, prev)
    lut = gain_lut(sigma, cfg)
    gain = cv2.LUT(diff, lut)
    out = cv2.add(cv2.multiply(x, gain, scale=1.0 / 255.0),
                  cv2.multiply(prev, cv2.bitwise_not(gain), scale=1.0 / 255.0))  # 255 - gain
    sub = diff[::4, ::4]  # every 16th pixel is plenty for a fraction
    static = float(np.count_nonzero(lut[sub] < 255)) / sub.size
    return out, out, DenoiseState(sigma, True, static)
