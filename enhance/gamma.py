"""Adaptive gamma correction: AGCWD (global tone curve) and illumination-adaptive 2-D gamma.

- AGCWD: Huang, Cheng, Chiu, "Efficient contrast enhancement using adaptive gamma correction with
  weighting distribution", IEEE TIP 22(3), 2013. Weighted pdf (their eq. 6)
  ``pdf_w = pdf_max ((pdf - pdf_min) / (pdf_max - pdf_min))^alpha``, ``cdf_w`` its normalised
  cumulative sum (eq. 7), ``gamma(l) = 1 - cdf_w(l)`` and ``T(l) = l_max (l / l_max)^gamma(l)`` (eq. 8).
- Illumination-adaptive gamma (the 2-D gamma used by low-light SLAM front ends, e.g. Lee et al.'s
  adaptive 2-D gamma): illumination ``I`` = mean of Gaussian blurs of the luminance at several scales,
  computed on a down-sampled copy; per-pixel ``gamma(x, y) = g0 * base^((m - I) / m)``, ``m = mean(I)``.
  ``g0 = 1`` is the published form; with a ``target`` brightness lvio sets ``g0 = log(target) / log(m)``
  so that the mean illumination maps to ``target`` (an exposure normalisation for very dark frames).

Both operate on 8-bit luminance (see :mod:`lvio.enhance.color`); the per-pixel power is evaluated
as ``exp(gamma * log(x))`` with a 256-entry log table and OpenCV's vectorised ``multiply``/``exp``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from lvio.enhance.color import Space, apply_on_luminance

_LEVELS = np.arange(256, dtype=np.float64) / 255.0
# log(l / 255), floored at half a grey level: exact black joins the noise floor (a black frame
# stays flat, it is not textured), and the curve has no infinite slope at 0.
_LOG_TABLE = np.log(np.maximum(_LEVELS, 0.5 / 255.0)).astype(np.float32)


def agcwd_lut(lum: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """The AGCWD tone curve (256-entry uint8 LUT) for an 8-bit luminance image (Huang 2013, eqs. 6-8)."""
    hist = cv2.calcHist([lum], [0], None, [256], [0, 256]).ravel().astype(np.float64)
    pdf = hist / max(hist.sum(), 1.0)
    lo, hi = pdf.min(), pdf.max()
    if hi - lo <= 0:  # constant image: identity curve
        return np.arange(256, dtype=np.uint8)
    pdf_w = hi * ((pdf - lo) / (hi - lo)) ** alpha
    cdf_w = np.cumsum(pdf_w) / pdf_w.sum()
    gamma = 1.0 - cdf_w
    lut = 255.0 * _LEVELS**gamma
    lut[0] = 0.0  # 0^gamma = 0, also where gamma(0) = 0 (an all-black histogram)
    return np.clip(np.round(np.maximum.accumulate(lut)), 0, 255).astype(np.uint8)


def agcwd(img: np.ndarray, alpha: float = 0.5, space: Space = "v") -> np.ndarray:
    """AGCWD on the luminance of a gray or BGR image (uint8 or float in [0, 1])."""
    return apply_on_luminance(img, lambda v: cv2.LUT(v, agcwd_lut(v, alpha)), space)


@dataclass
class GammaState:
    """What the 2-D gamma saw and chose (health data; also carries state between frames)."""

    mean_illumination: float  # m, in [0, 1]
    g0: float  # global exponent applied on top of the per-pixel one
    gamma_min: float
    gamma_max: float
    white: float = 255.0  # 8-bit level stretched to full scale before the gamma
    noise: float = 0.0  # estimated input noise sigma (8-bit levels), 0 when not estimated
    noise_capped: bool = False  # g0 was raised so the lifted noise stays within the budget


def illumination(
    lum: np.ndarray, width: int = 160, sigmas: tuple[float, ...] = (0.01, 0.04, 0.12)
) -> tuple[np.ndarray, np.ndarray]:
    """Low-resolution illumination map in [0, 1] (mean of Gaussian blurs of the down-sampled
    luminance) and the down-sampled luminance itself.

    ``width``: pixels across the down-sampled copy (INTER_AREA); ``sigmas``: blur scales as fractions
    of the image width (scale-free, so 1280x720 and 320x180 behave alike).
    """
    h, w = lum.shape[:2]
    sw = max(1, min(w, int(width)))
    sh = max(1, int(round(h * sw / w)))
    small = cv2.resize(lum, (sw, sh), interpolation=cv2.INTER_AREA).astype(np.float32) * np.float32(1 / 255)
    acc = np.zeros_like(small)
    for s in sigmas:
        acc += blur(small, max(0.5, s * sw))
    return acc / np.float32(len(sigmas)), small


def blur(x: np.ndarray, sigma: float, min_sigma: float = 4.0) -> np.ndarray:
    """Gaussian blur of a float image; a blur wider than ``min_sigma`` px runs on a copy shrunk so
    that its sigma is ``min_sigma`` (INTER_AREA down, bilinear up): same result, far fewer taps."""
    h, w = x.shape[:2]
    f = min(1.0, min_sigma / sigma)
    sw, sh = max(2, int(round(w * f))), max(2, int(round(h * f)))
    if f >= 1.0 or sw >= w:
        return cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    small = cv2.resize(x, (sw, sh), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma * sw / w, borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def exposure_exponent(small: np.ndarray, local: np.ndarray, target: float, g_init: float,
                      lo: float = 0.15, hi: float = 1.0, iters: int = 6) -> float:
    """Global exponent ``g0`` with ``mean(small^(g0 * local)) = target`` (Newton on the low-res copy).

    ``small``: down-sampled luminance in [0, 1]; ``local``: the per-pixel modulation at the same size.
    """
    step = max(1, int(np.sqrt(small.size / 4096)))  # ~4k samples are plenty for a mean
    logx = np.log(np.maximum(small[::step, ::step], 0.5 / 255.0)) * local[::step, ::step]
    g0 = float(np.clip(g_init, lo, hi))
    for _ in range(iters):
        y = np.exp(g0 * logx)
        f = float(y.mean()) - target
        df = float((y * logx).mean())
        if abs(f) < 1e-4 or df >= -1e-9:
            break
        g0 = float(np.clip(g0 - f / df, lo, hi))
    return g0


def gamma_map(
    illum: np.ndarray, base: float = 0.5, target: float | None = None, small: np.ndarray | None = None,
    max_g0: float = 1.0, min_g0: float = 0.15, mean: float | None = None,
) -> tuple[np.ndarray, GammaState]:
    """Per-pixel exponent from an illumination map: ``g0 * base^clip((m - I) / m, -1, 1)``, ``m = mean(I)``
    (or ``mean``, e.g. temporally smoothed).

    ``g0`` is 1 without a target; with one it is the exponent that maps the mean brightness of
    ``small`` (the down-sampled luminance; ``illum`` if not given) to ``target``
    (:func:`exposure_exponent`), clipped to [min_g0, max_g0] (max 1: never darken globally).
    """
    m = min(max(float(illum.mean() if mean is None else mean), 1.0 / 255.0), 1.0 - 1e-6)
    rel = np.clip((np.float32(m) - illum) / np.float32(m), -1.0, 1.0)
    local = np.power(np.float32(base), rel).astype(np.float32)
    if target is None:
        g0 = 1.0
    else:
        src = illum if small is None else small
        g0 = exposure_exponent(src, local, target, np.log(target) / np.log(m), min_g0, max_g0)
    g = (np.float32(g0) * local).astype(np.float32)
    return g, GammaState(m, g0, float(g.min()), float(g.max()))


def white_point(lum: np.ndarray, pct: float = 99.9, floor: int = 16) -> int:
    """Luminance level (8-bit) below which ``pct`` % of the pixels lie, at least ``floor``.

    Counted on every 4th row and column (nearest-neighbour decimation): 1/16 of the pixels.
    """
    h, w = lum.shape[:2]
    if h * w > 65536:
        lum = cv2.resize(lum, (max(1, w // 4), max(1, h // 4)), interpolation=cv2.INTER_NEAREST)
    hist = cv2.calcHist([lum], [0], None, [256], [0, 256]).ravel()
    cdf = np.cumsum(hist) / max(hist.sum(), 1.0)
    return int(max(floor, min(255, int(np.searchsorted(cdf, pct / 100.0)))))


_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def noise_sigma(lum: np.ndarray) -> float:
    """Gaussian noise sigma (8-bit levels): Immerkaer, "Fast noise variance estimation", CVIU 64(2),
    1996: ``sigma = sqrt(pi/2) / 6 * mean |I * N|`` with the Laplacian-difference mask N. Run on
    every 4th row and column (nearest decimation keeps i.i.d. noise unchanged)."""
    h, w = lum.shape[:2]
    if h * w > 65536:
        lum = cv2.resize(lum, (max(3, w // 4), max(3, h // 4)), interpolation=cv2.INTER_NEAREST)
    r = cv2.filter2D(lum.astype(np.float32), -1, _IMMERKAER)[1:-1, 1:-1]
    return float(np.sqrt(np.pi / 2.0) / 6.0 * cv2.mean(np.abs(r))[0])


def noise_capped_g0(g0: float, mean: float, white: float, sigma: float, max_noise: float) -> float:
    """Smallest exponent >= ``g0`` whose slope at the mean level keeps the lifted noise within budget:
    ``sigma * d/dx[(x / w)^g] = sigma * g (m / w)^(g - 1) / w <= max_noise`` (levels; bisection)."""
    w = max(white / 255.0, 1e-3)
    r = min(max(mean, 0.5 / 255.0) / w, 1.0)

    def out_noise(g: float) -> float:
        return sigma * g * r ** (g - 1.0) / w

    if out_noise(g0) <= max_noise or r >= 1.0:
        return g0
    lo, hi = g0, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if out_noise(mid) <= max_noise else (mid, hi)
    return hi


def log_table(white: float = 255.0) -> np.ndarray:
    """256-entry float32 ``log(min(1, x / white))``, x floored at half a grey level."""
    if white >= 255.0:
        return _LOG_TABLE
    return np.log(np.clip(_LEVELS * (255.0 / white), 0.5 / 255.0, 1.0)).astype(np.float32)


def gamma_lut(g: float, white: float = 255.0) -> np.ndarray:
    """uint8 LUT of ``255 min(1, x / white)^g``."""
    return cv2.convertScaleAbs(np.exp(np.float32(g) * log_table(white)), alpha=255.0)


def apply_log_curve(lum: np.ndarray, curve: np.ndarray, local_small: np.ndarray, max_err: float = 0.5) -> np.ndarray:
    """``255 exp(curve[x] * l(x, y))``: a global tone curve given as its log (256 entries, <= 0)
    raised to a smooth per-pixel power ``l`` up-sampled bilinearly from low resolution.

    Fast path: interpolate linearly in ``l`` between the 8-bit LUTs of the extreme powers with an
    up-sampled 8-bit weight (all 8-bit OpenCV calls); taken when the interpolation error bound
    ``max_t 255 (dl t)^2 / 8 exp(l_min t)`` is below ``max_err`` grey levels. Otherwise exact:
    one float LUT, multiply and ``cv2.exp``.
    """
    h, w = lum.shape[:2]
    curve = curve.astype(np.float32)
    l_lo, l_hi = float(local_small.min()), float(local_small.max())
    dl = l_hi - l_lo
    if dl <= 1e-6:
        return cv2.LUT(lum, cv2.convertScaleAbs(np.exp(np.float32(l_lo) * curve), alpha=255.0))
    bound = 255.0 * float(np.max((dl * curve) ** 2 / 8.0 * np.exp(l_lo * curve)))
    if bound <= max_err:
        y_a = cv2.LUT(lum, cv2.convertScaleAbs(np.exp(np.float32(l_lo) * curve), alpha=255.0))  # brighter
        y_b = cv2.LUT(lum, cv2.convertScaleAbs(np.exp(np.float32(l_hi) * curve), alpha=255.0))
        w_small = cv2.convertScaleAbs(local_small - np.float32(l_lo), alpha=255.0 / dl)
        wgt = cv2.resize(w_small, (w, h), interpolation=cv2.INTER_LINEAR)
        return cv2.subtract(y_a, cv2.multiply(cv2.subtract(y_a, y_b), wgt, scale=1.0 / 255.0))
    lmap = cv2.resize(local_small, (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.convertScaleAbs(cv2.exp(cv2.multiply(cv2.LUT(lum, curve), lmap)), alpha=255.0)


def apply_gamma_map(lum: np.ndarray, g_small: np.ndarray, white: float = 255.0, max_err: float = 0.5) -> np.ndarray:
    """``255 min(1, x / white)^g`` with the exponent map ``g`` at low resolution (8-bit in/out)."""
    return apply_log_curve(lum, log_table(white), g_small, max_err)


def illumination_gamma_luma(
    lum: np.ndarray, base: float = 0.5, target: float | None = None, width: int = 160,
    sigmas: tuple[float, ...] = (0.01, 0.04, 0.12), white_pct: float | None = None,
    smooth: Callable[[str, np.ndarray], np.ndarray] | None = None, min_g0: float = 0.15,
    max_noise: float | None = None,
) -> tuple[np.ndarray, GammaState]:
    """2-D adaptive gamma on 8-bit luminance; returns the output and what it chose.

    ``white_pct``: first stretch the ``white_pct`` percentile level to full scale (None: no
    stretch). The output is ``255 exp(C[x] * local(x, y))`` with the global curve
    ``C = g0 log(min(1, x / white))``. ``max_noise``: noise budget (8-bit levels) -- ``g0`` is raised
    until the estimated input noise, amplified by the curve's slope at the mean level, stays within it
    (:func:`noise_capped_g0`; None: no cap). ``smooth(name, value)``: optional temporal filter of that
    global curve and of ``m`` (``Enhancer`` passes a moving average), so that a lamp entering the
    view eases the whole frame to its new tone curve instead of making it jump.
    """
    white = 255.0 if white_pct is None else float(white_point(lum, white_pct))
    illum, small = illumination(lum, width, sigmas)
    mean_in = float(small.mean())  # input mean level, before the white stretch
    # m is smoothed in the frame's own units (before the white stretch, which changes per frame)
    m = None if smooth is None else float(smooth("mean", np.float64(illum.mean())))
    if white < 255.0:
        k = np.float32(255.0 / white)
        illum = np.minimum(illum * k, np.float32(1.0))
        small = np.minimum(small * k, np.float32(1.0))
        m = None if m is None else min(1.0, m * float(k))
    g, state = gamma_map(illum, base, target, small=small, min_g0=min_g0, mean=m)
    state.white = white
    if max_noise is not None and target is not None:
        state.noise = noise_sigma(lum)
        g0 = noise_capped_g0(state.g0, mean_in, white, state.noise, max_noise)
        if g0 > state.g0:
            g = g * np.float32(g0 / state.g0)
            state.g0, state.noise_capped = g0, True
            state.gamma_min, state.gamma_max = float(g.min()), float(g.max())
    curve = np.float32(state.g0) * log_table(white)
    if smooth is not None:
        curve = smooth("curve", curve)
    return apply_log_curve(lum, curve, g / np.float32(state.g0)), state


def illumination_gamma(
    img: np.ndarray, base: float = 0.5, target: float | None = None, width: int = 160,
    sigmas: tuple[float, ...] = (0.01, 0.04, 0.12), white_pct: float | None = None, space: Space = "v",
) -> np.ndarray:
    """Illumination-adaptive 2-D gamma on a gray or BGR image (uint8 or float in [0, 1])."""
    return apply_on_luminance(
        img, lambda v: illumination_gamma_luma(v, base, target, width, sigmas, white_pct=white_pct)[0], space)
