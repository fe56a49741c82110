"""Image-quality metrics against a normal-light reference (the LOL protocol used in lvio).

Protocol (fixed): sRGB 8-bit images, the full image (no border crop), no GT-mean brightness
correction, one score per image pair, then the mean over pairs.

- PSNR: ``10 log10(255^2 / MSE)`` with the MSE over all pixels and channels (``cv2.PSNR``).
- SSIM: Wang, Bovik, Sheikh, Simoncelli, IEEE TIP 13(4), 2004: 11x11 Gaussian window, sigma 1.5,
  K1 = 0.01, K2 = 0.03, L = 255, per channel, averaged over channels (``cv2.quality.QualitySSIM``).
- Delta-E: CIEDE2000 (Sharma, Wu, Dalal, Color Res. Appl. 30(1), 2005; kL = kC = kH = 1) per pixel
  between the CIELAB (D65, sRGB companding, ``cv2.cvtColor``) values, averaged over the image.

No-reference NIQE / BRISQUE are not provided: no maintained package ships their model parameters
for offline use with this stack (OpenCV's ``QualityBRISQUE`` needs model files its wheel lacks).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from lvio.errors import DataError


@dataclass
class QualityScores:
    psnr_db: float
    ssim: float
    delta_e: float


def _pair(pred: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from lvio.enhance.color import to_u8

    p, _ = to_u8(pred)
    r, _ = to_u8(ref)
    if p.shape != r.shape:
        raise DataError(f"image sizes differ: {p.shape} vs {r.shape}", "quality metrics",
                        "compare an image with its reference of the same size")
    return p, r


def psnr(pred: np.ndarray, ref: np.ndarray) -> float:
    """PSNR in dB (8-bit, all channels); ``inf`` for identical images."""
    p, r = _pair(pred, ref)
    mse = float(np.mean((p.astype(np.float64) - r.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else float(10.0 * np.log10(255.0**2 / mse))


def ssim(pred: np.ndarray, ref: np.ndarray) -> float:
    """Mean SSIM (Wang 2004, Gaussian 11x11 sigma 1.5), averaged over channels."""
    p, r = _pair(pred, ref)
    channels = 1 if p.ndim == 2 else p.shape[2]
    score, _ = cv2.quality.QualitySSIM_compute(r, p)
    return float(np.mean(score[:channels]))


def bgr_to_lab(img: np.ndarray) -> np.ndarray:
    """CIELAB (L 0..100, a, b) float32 of an 8-bit BGR (or gray) sRGB image, D65."""
    from lvio.enhance.color import to_u8

    a, _ = to_u8(img)
    if a.ndim == 2 or a.shape[2] == 1:
        a = cv2.cvtColor(a.reshape(a.shape[0], a.shape[1]), cv2.COLOR_GRAY2BGR)
    return cv2.cvtColor(a.astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)


def ciede2000(lab1: np.ndarray, lab2: np.ndarray) -> np.ndarray:
    """CIEDE2000 colour difference of CIELAB arrays (..., 3) (Sharma et al. 2005, eqs. 1-22)."""
    lab1 = np.asarray(lab1, dtype=np.float64)
    lab2 = np.asarray(lab2, dtype=np.float64)
    L1, a1, b1 = lab1[..., 0], lab1[..., 1], lab1[..., 2]
    L2, a2, b2 = lab2[..., 0], lab2[..., 1], lab2[..., 2]
    c_bar = 0.5 * (np.hypot(a1, b1) + np.hypot(a2, b2))
    c7 = c_bar**7
    g = 0.5 * (1.0 - np.sqrt(c7 / (c7 + 25.0**7)))
    a1p, a2p = (1.0 + g) * a1, (1.0 + g) * a2
    c1p, c2p = np.hypot(a1p, b1), np.hypot(a2p, b2)
    h1p = np.mod(np.arctan2(b1, a1p), 2 * np.pi)
    h2p = np.mod(np.arctan2(b2, a2p), 2 * np.pi)
    zero = (c1p * c2p) == 0
    dL = L2 - L1
    dC = c2p - c1p
    dh = h2p - h1p
    dh = np.where(dh > np.pi, dh - 2 * np.pi, np.where(dh < -np.pi, dh + 2 * np.pi, dh))
    dh = np.where(zero, 0.0, dh)
    dH = 2.0 * np.sqrt(c1p * c2p) * np.sin(dh / 2.0)
    L_bar = 0.5 * (L1 + L2)
    c_bar_p = 0.5 * (c1p + c2p)
    hsum = h1p + h2p
    h_bar = np.where(np.abs(h1p - h2p) <= np.pi, 0.5 * hsum,
                     np.where(hsum < 2 * np.pi, 0.5 * (hsum + 2 * np.pi), 0.5 * (hsum - 2 * np.pi)))
    h_bar = np.where(zero, hsum, h_bar)
    t = (1.0 - 0.17 * np.cos(h_bar - np.radians(30)) + 0.24 * np.cos(2 * h_bar)
         + 0.32 * np.cos(3 * h_bar + np.radians(6)) - 0.20 * np.cos(4 * h_bar - np.radians(63)))
    d_theta = np.radians(30) * np.exp(-(((np.degrees(h_bar) - 275.0) / 25.0) ** 2))
    cp7 = c_bar_p**7
    r_c = 2.0 * np.sqrt(cp7 / (cp7 + 25.0**7))
    l50 = (L_bar - 50.0) ** 2
    s_l = 1.0 + 0.015 * l50 / np.sqrt(20.0 + l50)
    s_c = 1.0 + 0.045 * c_bar_p
    s_h = 1.0 + 0.015 * c_bar_p * t
    r_t = -np.sin(2.0 * d_theta) * r_c
    tl, tc, th = dL / s_l, dC / s_c, dH / s_h
    return np.sqrt(np.maximum(tl**2 + tc**2 + th**2 + r_t * tc * th, 0.0))


def delta_e(pred: np.ndarray, ref: np.ndarray) -> float:
    """Mean CIEDE2000 over the image (BGR or gray 8-bit sRGB)."""
    p, r = _pair(pred, ref)
    return float(ciede2000(bgr_to_lab(p), bgr_to_lab(r)).mean())


def quality(pred: np.ndarray, ref: np.ndarray) -> QualityScores:
    """PSNR, SSIM and Delta-E of ``pred`` against the normal-light ``ref``."""
    return QualityScores(psnr(pred, ref), ssim(pred, ref), delta_e(pred, ref))
