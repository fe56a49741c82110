"""Derived low-light frames: darken a normal image the way a dark camera would, add a lamp.

Used for sequences that have no real low-light twin (label results from these as *derived*):
``darken`` applies an exposure gain in linear light (sRGB companding approximated by gamma 2.2),
Poisson-Gaussian sensor noise and 8-bit quantisation; ``add_lamp`` adds a saturating back-light
(a lamp in view with an inverse-square halo). Seeded, deterministic.
"""

from __future__ import annotations

import numpy as np


def darken(img: np.ndarray, gain: float = 0.03, read_noise: float = 1.0, photons: float = 2000.0,
           seed: int = 0) -> np.ndarray:
    """uint8 image scaled by ``gain`` in linear light, with shot noise (``photons`` at full scale)
    and Gaussian read noise (``read_noise`` in 8-bit levels)."""
    rng = np.random.default_rng(seed)
    lin = (img.astype(np.float32) / 255.0) ** 2.2 * gain
    shot = rng.poisson(lin * photons).astype(np.float32) / photons
    out = 255.0 * np.clip(shot, 0, 1) ** (1 / 2.2) + rng.normal(0.0, read_noise, img.shape).astype(np.float32)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)


def add_lamp(img: np.ndarray, center: tuple[float, float] = (0.7, 0.35), radius: float = 0.03,
             strength: float = 0.3) -> np.ndarray:
    """Add a lamp at ``center`` (fractions of width, height): a saturated core of ``radius`` (fraction
    of the width) and an inverse-square halo of ``strength`` times full scale (linear light) at the
    core edge."""
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    r = np.hypot(xx - center[0] * w, yy - center[1] * h) / (radius * w)
    halo = np.where(r <= 1.0, np.float32(1.0), strength / np.maximum(r, 1.0) ** 2)  # saturated core
    lin = (img.astype(np.float32) / 255.0) ** 2.2
    if img.ndim == 3:
        halo = halo[:, :, None]
    out = 255.0 * np.clip(lin + halo, 0.0, 1.0) ** (1 / 2.2)
    return np.clip(np.round(out), 0, 255).astype(np.uint8)
