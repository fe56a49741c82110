"""Classical baselines the default pipeline is compared against (all on 8-bit luminance).

- Histogram equalisation: ``cv2.equalizeHist`` (global).
- Multi-scale Retinex: Jobson, Rahman, Woodell, IEEE TIP 6(7), 1997:
  ``R = sum_i w_i [log(I) - log(G_sigma_i * I)]`` with equal weights and sigmas 15/80/250 px for a
  ~250 px image (scaled here with the image width), followed by their "simplest colour balance"
  stretch (clip ``clip`` % at each end). Large blurs run on a down-sampled copy.
- Dehaze of the inverted image: Dong et al., "Fast efficient algorithm for enhancement of low
  lighting video", ICME 2011: a dark image inverted looks hazy; remove the haze with He, Sun, Tang's
  dark channel prior (CVPR 2009: ``t = 1 - omega * dark(R / A)``, ``J = (R - A) / max(t, t0) + A``;
  transmission refined with the guided filter, He et al. ECCV 2010) and invert back.
"""

from __future__ import annotations

import cv2
import numpy as np
from lvio.enhance.color import Space, apply_on_luminance


def histeq(img: np.ndarray, space: Space = "v") -> np.ndarray:
    """Global histogram equalisation of the luminance."""
    return apply_on_luminance(img, cv2.equalizeHist, space)


def _blur_lowres(x: np.ndarray, sigma: float, max_side: int = 256) -> np.ndarray:
    """Gaussian blur with ``sigma`` (full-res px); large blurs run on a down-sampled copy."""
    h, w = x.shape
    f = min(1.0, max(max_side / max(h, w), 8.0 / max(sigma, 1e-6)))
    if f >= 1.0:
        return cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
    small = cv2.resize(x, (max(1, int(w * f)), max(1, int(h * f))), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma * f, borderType=cv2.BORDER_REFLECT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def msr_luma(lum: np.ndarray, sigmas: tuple[float, ...] = (15.0, 80.0, 250.0), ref_width: float = 250.0,
             clip: float = 1.0) -> np.ndarray:
    x = lum.astype(np.float32) + 1.0
    logx = np.log(x)
    scale = lum.shape[1] / ref_width
    r = np.zeros_like(x)
    for s in sigmas:
        r += logx - np.log(_blur_lowres(x, s * scale))
    r /= len(sigmas)
    lo, hi = np.percentile(r, [clip, 100.0 - clip])
    if hi - lo < 1e-6:
        return lum.copy()  # no structure to stretch (constant image)
    return cv2.convertScaleAbs(r, alpha=255.0 / (hi - lo), beta=-255.0 * lo / (hi - lo))


def msr(img: np.ndarray, sigmas: tuple[float, ...] = (15.0, 80.0, 250.0), clip: float = 1.0,
        space: Space = "v") -> np.ndarray:
    """Multi-scale Retinex (Jobson 1997) on the luminance, simplest-colour-balance stretch."""
    return apply_on_luminance(img, lambda v: msr_luma(v, sigmas, clip=clip), space)


def dehaze_inverted_luma(lum: np.ndarray, omega: float = 0.8, patch: int = 15, t0: float = 0.1,
                         top: float = 0.001, guided_eps: float = 1e-3) -> np.ndarray:
    r = (255 - lum).astype(np.float32) / 255.0
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (patch, patch))
    dark = cv2.erode(r, kernel)
    n = max(1, int(top * dark.size))
    idx = np.argpartition(dark.ravel(), -n)[-n:]
    a = float(max(r.ravel()[idx].max(), 1e-3))
    t = 1.0 - omega * cv2.erode(r / a, kernel)
    t = cv2.ximgproc.guidedFilter(r, t.astype(np.float32), patch * 4, guided_eps)
    j = (r - a) / np.maximum(t, t0) + a
    return cv2.convertScaleAbs(1.0 - np.clip(j, 0.0, 1.0), alpha=255.0)


def dehaze_inverted(img: np.ndarray, omega: float = 0.8, patch: int = 15, space: Space = "v") -> np.ndarray:
    """Dong 2011: invert, dark-channel dehaze (He 2009), invert back; on the luminance."""
    return apply_on_luminance(img, lambda v: dehaze_inverted_luma(v, omega, patch), space)
