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
    """``weight``: newest frame's weight where static (1: off; 0.4 measured in :mod:`lvio.enhance.pipeline`);
    ``motion_k``: a change beyond this many noise sigmas counts as motion; ``min_noise``: 8-bit levels
    below which the stage is skipped."""

    weight: float = 0.4
    motion_k: float = 3.0
    min_noise: float = 8.0


@dataclass
class DenoiseState:
    """What the temporal stage saw (health data)."""

    noise: float  # estimated noise of the frame entering the stage (8-bit levels)
    applied: bool  # False: first frame, noise below min_noise, or weight 1
    static_fraction: float = 0.0  # fraction of pixels averaged with the history (kappa < 1)


_D = np.arange(256, dtype=np.float64)


def _kappa(sigma: float, cfg: TemporalDenoiseConfig) -> np.ndarray:
    """kappa(d) for d = 0..255 (plain ufuncs: np.clip's overhead is 10x this 256-entry work)."""
    w = min(max(float(cfg.weight), 0.0), 1.0)
    ks = max(cfg.motion_k * sigma, 1e-3)
    ramp = np.minimum(np.maximum((_D - ks) * (1.0 / ks), 0.0), 1.0)
    return ramp * (1.0 - w) + w


def gain_lut(sigma: float, cfg: TemporalDenoiseConfig) -> np.ndarray:
    """uint8 LUT: |x_t - y_{t-1}| (8-bit levels) -> 255 kappa (the newest frame's weight)."""
    return np.round(255.0 * _kappa(sigma, cfg)).astype(np.uint8)


def pull_lut(sigma: float, cfg: TemporalDenoiseConfig) -> np.ndarray:
    """uint8 LUT: ``d = |x_t - y_{t-1}|`` -> ``q = d - round(kappa(d) d)``, how far the output stays
    from the newest frame towards the history (kappa depends on ``d`` alone, so gain and product are
    one table)."""
    return (_D - np.round(_kappa(sigma, cfg) * _D)).astype(np.uint8)


def temporal_denoise(
    x: np.ndarray, prev: np.ndarray | None, cfg: TemporalDenoiseConfig, sigma: float | None = None
) -> tuple[np.ndarray, np.ndarray, DenoiseState]:
    """One step of the recursive filter on 8-bit luminance ``x`` with the 8-bit history ``prev`` (or
    None). Returns (output, new history = output, state). ``sigma``: the noise (estimated if None).

    ``y_t = x_t -+ q[|x_t - y_{t-1}|]`` towards ``y_{t-1}`` (:func:`pull_lut`): absdiff, one 256-entry
    table and four saturating min/max/add/subtract passes, each one whole-image 8-bit OpenCV call
    (OpenCV 5 spreads these over its own threads; two row bands on a Python worker thread measured
    0.70 vs 0.52 ms per 1280x720 frame, load 2.3); one rounding (<= 0.5 levels) per step.
    """
    sigma = noise_sigma(x) if sigma is None else float(sigma)
    if prev is None or prev.shape != x.shape or prev.dtype != np.uint8 or cfg.weight >= 1.0 or sigma < cfg.min_noise:
        return x, x, DenoiseState(sigma, False)
    kappa = _kappa(sigma, cfg)
    lut = (_D - np.round(kappa * _D)).astype(np.uint8)  # pull_lut
    full = np.flatnonzero(np.round(255.0 * kappa) == 255.0)  # gain_lut == 255: from the newest frame
    moving = int(full[0]) if full.size else 256
    diff = cv2.absdiff(x, prev)
    q = cv2.LUT(diff, lut)
    # y = x - q where x > prev, x + q where x < prev: with a = x - q <= b = x + q (saturating),
    # y = max(a, min(b, prev)) (x > prev: prev <= a; x < prev: b <= prev; x = prev: q = 0)
    out = cv2.max(cv2.subtract(x, q), cv2.min(cv2.add(x, q), prev))
    sample = diff[::4, ::4]  # static fraction over every 4th row and column
    return out, out, DenoiseState(sigma, True, float(np.count_nonzero(sample < moving)) / sample.size)
