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

Both operate on 8-bit luminance (see :mod:`lvio.enhance.color`). Cost (1280x720 gray, 2 cores):
the frame statistics (white point, noise) use every 4th row and column, the exposure solve a
1024-bin histogram of a 160 px copy made by 2x2 halvings (the illumination map's blurs only run
when there is a per-pixel term, ``base`` < 1). The full-resolution work is one table look-up for a
global curve (``base`` 1, lvio's default: one ``cv2.LUT``, which OpenCV 5 runs on its own thread
pool), or for the per-pixel power ``exp(gamma * log(x))`` an interpolation between two 8-bit tone
curves read with one 16-bit table look-up and a weight up-sampled band by band
(:func:`apply_log_curve`, :func:`upsample_rows`) on two row bands in parallel
(:mod:`lvio.enhance.parallel`). Measured with
``lvio bench enhance`` (gamma_stage_ms; default_local_ms with the per-pixel term): see
:mod:`lvio.tools.bench_enhance`.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from lvio.enhance.color import Space, apply_on_luminance
from lvio.enhance.parallel import run_rows, spawn

_LEVELS = np.arange(256, dtype=np.float64) / 255.0
# log(l / 255), floored at half a grey level: exact black joins the noise floor (a black frame
# stays flat, it is not textured), and the curve has no infinite slope at 0.
_LOG_TABLE = np.log(np.maximum(_LEVELS, 0.5 / 255.0)).astype(np.float32)
_LITTLE_ENDIAN = sys.byteorder == "little"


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


def decimate(lum: np.ndarray, factor: int = 4, min_pixels: int = 65536) -> np.ndarray:
    """Every ``factor``-th row and column (nearest neighbour) of an image larger than ``min_pixels``:
    the shared sample for the frame statistics (white point, noise), whose i.i.d. noise it keeps."""
    h, w = lum.shape[:2]
    if h * w <= min_pixels:
        return lum
    return cv2.resize(lum, (max(3, w // factor), max(3, h // factor)), interpolation=cv2.INTER_NEAREST)


def area_resize(img: np.ndarray, sw: int, sh: int) -> np.ndarray:
    """INTER_AREA down-sampling of 8-bit ``img`` to (sw, sh), as float32 in [0, 1].

    When the size ratio is a power of two (1280x720 -> 160x90): one 2x2 halving in 8 bit (OpenCV's
    fast path, ~30 us; rounding bias 1/8 level) and float halvings after it, the one-step
    INTER_AREA result (to that rounding) at a tenth of its cost. Otherwise one INTER_AREA step.
    """
    h, w = img.shape[:2]
    f = w // sw if sw > 0 else 0
    if f >= 2 and f & (f - 1) == 0 and w == f * sw and h == f * sh:
        img = cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA).astype(np.float32)
        while img.shape[1] > sw:
            img = cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)
        return img * np.float32(1 / 255)
    return cv2.resize(img, (sw, sh), interpolation=cv2.INTER_AREA).astype(np.float32) * np.float32(1 / 255)


def _small_size(lum: np.ndarray, width: int) -> tuple[int, int]:
    h, w = lum.shape[:2]
    sw = max(1, min(w, int(width)))
    return sw, max(1, int(round(h * sw / w)))


def illumination(
    lum: np.ndarray, width: int = 160, sigmas: tuple[float, ...] = (0.01, 0.04, 0.12)
) -> tuple[np.ndarray, np.ndarray]:
    """Low-resolution illumination map in [0, 1] (mean of Gaussian blurs of the down-sampled
    luminance) and the down-sampled luminance itself.

    ``width``: pixels across the down-sampled copy (INTER_AREA, :func:`area_resize`); ``sigmas``: blur
    scales as fractions of the image width (scale-free, so 1280x720 and 320x180 behave alike). The
    blurs share one pyramid of 2x2 halvings (:func:`blur`).
    """
    small = area_resize(lum, *_small_size(lum, width))
    sw = small.shape[1]
    pyramid = [small]
    acc = None
    for s in sigmas:
        b = blur(small, max(0.5, s * sw), pyramid=pyramid)
        acc = b if acc is None else cv2.add(acc, b)
    if acc is None:
        return small.copy(), small
    return (acc * np.float32(1.0 / len(sigmas)) if len(sigmas) > 1 else acc), small


def blur(x: np.ndarray, sigma: float, min_sigma: float = 4.0, pyramid: list[np.ndarray] | None = None) -> np.ndarray:
    """Gaussian blur of a float image; a blur wider than ``min_sigma`` px runs on a copy shrunk by
    2^k (2x2 INTER_AREA halvings, k the smallest with ``sigma / 2^k <= min_sigma``; bilinear back
    up): the same result to within the box and bilinear kernels' extra width (<= 3 % of sigma),
    at a small fraction of the taps. ``pyramid``: [x, x/2, ...] cache shared between calls."""
    h, w = x.shape[:2]
    levels = pyramid if pyramid is not None else [x]
    k = 0
    while sigma / 2**k > min_sigma and min(levels[k].shape[:2]) >= 4:
        if len(levels) == k + 1:
            lv = levels[k]
            levels.append(cv2.resize(lv, (lv.shape[1] // 2, lv.shape[0] // 2), interpolation=cv2.INTER_AREA))
        k += 1
    src = levels[k]
    out = cv2.GaussianBlur(src, (0, 0), sigma * src.shape[1] / w, borderType=cv2.BORDER_REFLECT)
    return out if k == 0 else cv2.resize(out, (w, h), interpolation=cv2.INTER_LINEAR)


def exposure_exponent(small: np.ndarray, local: np.ndarray | None, target: float, g_init: float,
                      lo: float = 0.15, hi: float = 1.0, iters: int = 8, bins: int = 1024) -> float:
    """Global exponent ``g0`` with ``mean(small^(g0 * local)) = target`` (Newton on the low-res copy).

    ``small``: down-sampled luminance in [0, 1]; ``local``: the per-pixel modulation at the same size
    (None: 1). The mean runs over a ``bins``-bin histogram of ``local * log(small)`` (bins <= 0.007
    wide in log: a term is off by at most 0.35 %, second order ~2e-6 for samples spread over a bin;
    tested against the pixel mean to 2e-3), so each Newton step is <= 1024 terms, not one per pixel.
    """
    lx = cv2.log(np.maximum(np.ascontiguousarray(small, np.float32), np.float32(0.5 / 255.0)))
    if local is not None:
        lx = cv2.multiply(lx, local)
    floor = float(np.log(0.5 / 255.0)) * (1.0 if local is None else max(1.0, float(local.max())))
    edges = (floor - 1e-3, 1e-6)
    hist = cv2.calcHist([lx], [0], None, [bins], edges).ravel().astype(np.float64)
    step = (edges[1] - edges[0]) / bins
    c = edges[0] + step * (np.arange(bins) + 0.5)
    keep = hist > 0
    w, c = hist[keep] / max(float(hist.sum()), 1.0), c[keep]
    g0 = min(max(float(g_init), lo), hi)
    for _ in range(iters):
        y = w * np.exp(g0 * c)
        f = float(y.sum()) - target
        df = float(np.dot(y, c))
        if abs(f) < 1e-4 or df >= -1e-9:
            break
        g_new = min(max(g0 - f / df, lo), hi)
        if g_new == g0:  # pinned at a bound (e.g. min_g0 for a very dark frame): done
            break
        g0 = g_new
    return g0


def gamma_map(
    illum: np.ndarray, base: float = 0.5, target: float | None = None, small: np.ndarray | None = None,
    max_g0: float = 1.0, min_g0: float = 0.15, mean: float | None = None,
    on_local: Callable[[np.ndarray], None] | None = None,
) -> tuple[np.ndarray, GammaState]:
    """Per-pixel exponent from an illumination map: ``g0 * base^clip((m - I) / m, -1, 1)``, ``m = mean(I)``
    (or ``mean``, e.g. temporally smoothed).

    ``g0`` is 1 without a target; with one it is the exponent that maps the mean brightness of
    ``small`` (the down-sampled luminance; ``illum`` if not given) to ``target``
    (:func:`exposure_exponent`), clipped to [min_g0, max_g0] (max 1: never darken globally).
    ``on_local(local)``: called with the modulation ``base^...`` before ``g0`` is solved for.
    """
    m = min(max(float(illum.mean() if mean is None else mean), 1.0 / 255.0), 1.0 - 1e-6)
    flat = base == 1.0  # global gamma: no per-pixel term
    if flat:
        local = np.ones_like(illum, dtype=np.float32)
    else:
        rel = np.minimum(np.maximum((np.float32(m) - illum) * np.float32(1.0 / m), -1.0), 1.0)
        local = np.exp(rel * np.float32(np.log(base)), dtype=np.float32)  # base^rel
    if on_local is not None:
        on_local(local)
    if target is None:
        g0 = 1.0
    else:
        src = illum if small is None else small
        g0 = exposure_exponent(src, None if flat else local, target, np.log(target) / np.log(m), min_g0, max_g0)
    g = local * np.float32(g0)
    return g, GammaState(m, g0, float(g.min()), float(g.max()))


def white_point(lum: np.ndarray, pct: float = 99.9, floor: int = 16) -> int:
    """Luminance level (8-bit) below which ``pct`` % of the pixels lie, at least ``floor``.

    Counted on every 4th row and column (:func:`decimate`): 1/16 of the pixels.
    """
    return _white_point_of(decimate(lum), pct, floor)


def _white_point_of(sample: np.ndarray, pct: float, floor: int = 16) -> int:
    hist = cv2.calcHist([sample], [0], None, [256], [0, 256]).ravel()
    cdf = np.cumsum(hist) / max(hist.sum(), 1.0)
    return int(max(floor, min(255, int(np.searchsorted(cdf, pct / 100.0)))))


_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


def noise_sigma(lum: np.ndarray) -> float:
    """Gaussian noise sigma (8-bit levels): Immerkaer, "Fast noise variance estimation", CVIU 64(2),
    1996: ``sigma = sqrt(pi/2) / 6 * mean |I * N|`` with the Laplacian-difference mask N. Run on
    every 4th row and column (:func:`decimate`: nearest decimation keeps i.i.d. noise unchanged)."""
    return _noise_of(decimate(lum))


def _noise_of(sample: np.ndarray) -> float:
    if min(sample.shape[:2]) < 3:
        return 0.0
    r = cv2.filter2D(sample.astype(np.float32), -1, _IMMERKAER)[1:-1, 1:-1]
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


def _u8_curve(power: float, curve: np.ndarray) -> np.ndarray:
    """256-entry uint8 ``255 exp(power * curve)`` (rounded)."""
    return cv2.convertScaleAbs(np.exp(np.float32(power) * curve), alpha=255.0).ravel()


def weight_small(local_small: np.ndarray) -> tuple[float, float, np.ndarray | None]:
    """(l_min, l_max, t): the per-pixel power's range and its 8-bit interpolation weight
    ``t = 255 (l - l_min) / (l_max - l_min)`` at the low resolution of ``local_small`` (None: l constant)."""
    l_lo, l_hi = float(local_small.min()), float(local_small.max())
    if l_hi - l_lo <= 1e-6:
        return l_lo, l_hi, None
    return l_lo, l_hi, cv2.convertScaleAbs(local_small - np.float32(l_lo), alpha=255.0 / (l_hi - l_lo))


def upsample_rows(small: np.ndarray, w: int, h: int, rows: slice) -> np.ndarray:
    """Rows ``rows`` of ``cv2.resize(small, (w, h), INTER_LINEAR)``, computed from the few low-res rows
    they need (one row of margin each side, cropped: the same bytes) when w x h is an integer multiple
    of ``small``'s size; otherwise the whole resize, sliced."""
    sh, sw = small.shape[:2]
    fy, fx = h // sh, w // sw
    if fy * sh != h or fx * sw != w or fy < 1:
        return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)[rows]
    s0 = max(0, rows.start // fy - 1)
    s1 = min(sh, -(-rows.stop // fy) + 1)
    part = cv2.resize(small[s0:s1], (w, (s1 - s0) * fy), interpolation=cv2.INTER_LINEAR)
    return part[rows.start - s0 * fy: rows.stop - s0 * fy]


def apply_log_curve(lum: np.ndarray, curve: np.ndarray, local_small: np.ndarray, max_err: float = 1.0,
                    weight: tuple[float, float, np.ndarray | None] | None = None) -> np.ndarray:
    """``255 exp(curve[x] * l(x, y))``: a global tone curve given as its log (256 entries, <= 0)
    raised to a smooth per-pixel power ``l`` up-sampled bilinearly from low resolution.

    Fast path: interpolate linearly in ``l`` between the 8-bit curves of the extreme powers,
    ``y = y_a[x] - (y_a[x] - y_b[x]) t(x, y)`` with an up-sampled 8-bit weight ``t``
    (:func:`weight_small`, up-sampled band by band, :func:`upsample_rows`; ``weight``: already
    computed from ``local_small``); taken when the
    interpolation error bound ``max_t 255 (dl t)^2 / 8 exp(l_min t)`` is below ``max_err`` grey
    levels (the bound peaks at ``255 / (2 e^2) (dl / l_min)^2 = 17.3 (dl / l_min)^2``: with
    ``base`` 0.9 (the ``gamma2d`` method), ``l`` in [0.9, 1.11], it is <= 0.95, so that always takes
    this path; measured error vs exact <= 1 level incl. rounding). ``y_a`` and ``y_a - y_b`` come from
    ONE gather (a 16-bit table holding both bytes, split by ``cv2.split`` into given arrays); the
    split, scaled multiply and subtract run on two row bands in parallel
    (:func:`lvio.enhance.parallel.run_rows`). Otherwise (a strong local term, e.g. ``base`` 0.5)
    exact: a float table, multiply, ``cv2.exp`` -- 4-5x the cost (float temporaries; ~10 ms CPU
    per 1280x720 frame measured here, mostly page faults of fresh 3.7 MB float arrays).
    """
    h, w = lum.shape[:2]
    curve = curve.astype(np.float32).ravel()
    l_lo, l_hi, t = weight_small(local_small) if weight is None else weight
    dl = l_hi - l_lo
    if t is None:  # one global curve: one table look-up (parallel inside OpenCV; row bands cost more)
        return cv2.LUT(lum, _u8_curve(l_lo, curve))
    bound = 255.0 * float(np.max((dl * curve) ** 2 / 8.0 * np.exp(l_lo * curve)))
    if bound <= max_err:
        y_a, y_b = _u8_curve(l_lo, curve), _u8_curve(l_hi, curve)  # y_a >= y_b (curve <= 0)
        packed = (y_a.astype(np.uint16) << 8) | (y_a - y_b)
        out, d, y = np.empty((h, w), np.uint8), np.empty((h, w), np.uint8), np.empty((h, w), np.uint8)
        if t.shape[:2] != (h, w) and (h % t.shape[0] or w % t.shape[1]):  # no integer ratio: all at once
            t = cv2.resize(t, (w, h), interpolation=cv2.INTER_LINEAR)
        full = t.shape[:2] == (h, w)  # else t is the low-res weight, up-sampled band by band

        def band(r: slice) -> None:
            src = np.ascontiguousarray(lum[r])
            if _LITTLE_ENDIAN:  # into given arrays: a returned tuple costs 15x the split itself
                cv2.split(cv2.LUT(src, packed).view(np.uint8).reshape(src.shape[0], w, 2), [d[r], y[r]])
            else:
                cv2.LUT(src, y_a, dst=y[r])
                cv2.LUT(src, y_a - y_b, dst=d[r])
            tr = t[r] if full else upsample_rows(t, w, h, r)
            cv2.subtract(y[r], cv2.multiply(d[r], tr, dst=d[r], scale=1.0 / 255.0), dst=out[r])

        run_rows(band, h, w)
        return out
    lmap = cv2.resize(local_small, (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.convertScaleAbs(cv2.exp(cv2.multiply(cv2.LUT(lum, curve), lmap)), alpha=255.0)


def apply_gamma_map(lum: np.ndarray, g_small: np.ndarray, white: float = 255.0, max_err: float = 1.0) -> np.ndarray:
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
    def stats() -> tuple[float, float]:  # every 4th row and column: white point and noise
        sample = decimate(lum)
        noise = _noise_of(sample) if max_noise is not None and target is not None else 0.0
        return (255.0 if white_pct is None else float(_white_point_of(sample, white_pct))), noise

    if base == 1.0:  # global gamma: no map, only the down-sampled copy (exposure); too little work
        white, noise = stats()  # to hide a thread hand-off behind
        small = area_resize(lum, *_small_size(lum, width))
        illum = small
    else:
        job = spawn(stats)  # in parallel with the illumination map
        illum, small = illumination(lum, width, sigmas)
        white, noise = job.result()
    mean_in = float(small.mean())  # input mean level, before the white stretch
    # m is smoothed in the frame's own units (before the white stretch, which changes per frame)
    m = None if smooth is None else float(smooth("mean", np.float64(illum.mean())))
    if white < 255.0:
        k = np.float32(255.0 / white)
        illum = np.minimum(illum * k, np.float32(1.0))
        small = np.minimum(small * k, np.float32(1.0))
        m = None if m is None else min(1.0, m * float(k))
    prep: dict = {}

    def start_weight(local: np.ndarray) -> None:  # the low-res weight; up-sampled band by band
        prep["local"], prep["weight"] = local, weight_small(local)

    g, state = gamma_map(illum, base, target, small=small, min_g0=min_g0, mean=m, on_local=start_weight)
    state.white = white
    if max_noise is not None and target is not None:
        state.noise = noise
        g0 = noise_capped_g0(state.g0, mean_in, white, state.noise, max_noise)
        if g0 > state.g0:
            g = g * np.float32(g0 / state.g0)
            state.g0, state.noise_capped = g0, True
            state.gamma_min, state.gamma_max = float(g.min()), float(g.max())
    curve = np.float32(state.g0) * log_table(white)
    if smooth is not None:
        curve = smooth("curve", curve)
    return apply_log_curve(lum, curve, prep["local"], weight=prep["weight"]), state


def illumination_gamma(
    img: np.ndarray, base: float = 0.5, target: float | None = None, width: int = 160,
    sigmas: tuple[float, ...] = (0.01, 0.04, 0.12), white_pct: float | None = None, space: Space = "v",
) -> np.ndarray:
    """Illumination-adaptive 2-D gamma on a gray or BGR image (uint8 or float in [0, 1])."""
    return apply_on_luminance(
        img, lambda v: illumination_gamma_luma(v, base, target, width, sigmas, white_pct=white_pct)[0], space)
