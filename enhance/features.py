"""Point features for the enhancement benchmark, the same ones the visual front end uses.

Choice (stated once, used everywhere; the visual front end uses :func:`corners`): Shi-Tomasi
corners (``cv2.goodFeaturesToTrack``, the VINS / LVI-SAM detector) on the Rec. 601 gray
(:func:`gray_of`) with a noise-adaptive floor (:func:`noise_floor_mask`): a corner's minimum
eigenvalue must exceed ``noise_k`` times what the sensor noise of the local level produces (its
99.9th percentile), so that on a dark, gain-lifted frame noise and noisy straight edges do not fill
the corner budget (the relative ``quality`` threshold alone cannot do this: it scales with the
strongest corner, not with the noise). The floor is ``noise_k * c * s^2 * q_white``: s the local
Immerkaer sigma, q_white the white-noise percentile, c (:func:`noise_correlation`) the image's own
median corner response over that of white noise of the same s -- real (demosaiced, JPEG'd) noise
is spatially correlated, the high-pass sigma misses its low-frequency part (c ~ 17 for demosaiced
Bayer noise in gray) and without c the floor passed noise (500 corners/frame, the cap, on the
simulator's Bayer frames). ``noise_k`` 2.5, simulator roadway (Bayer sensor, 640x360, then default
enhancement, 60 frames, 21x21 LK, dark / back-lit stretch): k = 1.5 / 2 / 2.5 / 3 / 4 gave 447 / 245 /
139 / 81 / 30 corners per frame at 84.8 / 85.9 / 85.9 / 86.4 / 89.4 % LK success (dark) and 499 / 425 /
327 / 259 / 172 at 87.4 / 89.2 / 90.4 / 91.6 / 93.2 % (back-lit); without c (k 2.5, V = max channel):
500 / 500 at 79.5 / 86.7 %. Cost at 1280x720 (CPU time, median of 30, load ~2): 21.2 ms vs 19.2 ms
without c. Then

- consecutive frames (:func:`track`): pyramidal Lucas-Kanade tracking (41x41 window, 3 levels,
  OpenCV's termination: 30 iterations or 0.01 px) with a forward-backward check (1 px) and RANSAC
  fundamental-matrix verification (1 px, seeded) -- the VINS-Mono front end with a larger window;
- a low-light image against its normal-light twin (:func:`pair_stats` with ``same_pose``): LK
  assumes brightness constancy, which such a pair breaks by construction, so the corners are
  described with upright ORB descriptors (rBRIEF, 256 bit, ``cv2.ORB.compute``), matched by Hamming
  distance with Lowe's ratio test and a mutual-nearest check (``cv2.batchDistance``), and a match is
  verified when it lands within ``same_pose_px`` (3 px) of where it started.

The LK window (41, not VINS's 21): demosaiced (Bayer) sensor noise is spatially correlated, so a
21x21 window averages few independent noise samples and LK's solution wanders (a mono render of the
same simulator frames, white noise, tracked at 98.5 %). Measured on every sequence and every
method (60 frames each; the verification thresholds fixed at 1 px), window 21 / 27 / 31 / 35 / 41:
simulator dark stretch, then-default enhancement (``gamma.base`` 0.9, denoise weight 0.5) 85.9 /
87.9 / 88.6 / 89.4 / 90.5 %, raw 84.1 -> 92.1 %, AGCWD 60.8 -> 74.7 %; back-lit 90.4 / 92.3 / 92.8
/ 93.4 / 93.9 %, raw 87.0 -> 89.8 %, CLAHE 90.6 -> 93.7 %; from 21 to 41 success rises for every
method that keeps more than a few corners (CLAHE alone, 8 per frame in the dark, stays at 47-49 %;
HE and MSR keep 1 per frame there, 0 %). Re-measured at 41 on 2026-12-18 with the current code:
all of these reproduced except CLAHE back-lit, 94.0 %. EuRoC (plain, derived dark, derived
back-lit) at 41: 99.2-100 % for every method except MSR on the derived dark copy, 96.0 % (HE there
97.6 % at 21, 99.5 % at 41). Window 51 adds about one point more (dark 89.7 -> 90.7 % with the
global-gamma default at denoise weight 0.5) at 1.4x the LK cost; 4 or 2 pyramid levels and
tighter termination (40 iterations / 0.001 px) changed nothing (+-0.5 points); a Gaussian
pre-blur of the tracker's images (sigma 1 / 1.5 px, windows 21-31; raw, dehaze, AGCWD, gamma on
the dark stretch) lowered success by 2-6 points: low-passed noise still moves with the noise.
Cost per frame pair at 640x360 (one thread, CPU, load ~2, ~290-370 points): forward + backward LK
11.7-12.2 ms at 21x21, 20.7-23.8 ms at 41x41 (31x31 costs the same as 41x41 here), detection 7-8
ms; a front end tracking 150 points pays about half that.

Match success (the seed paper's measure) = verified matches / points extracted in the first image.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import cv2
import numpy as np
from lvio.enhance.color import luminance, to_u8

Verify = Literal["same_pose", "epipolar"]


@dataclass
class FeatureConfig:
    max_corners: int = 500
    quality: float = 0.01  # Shi-Tomasi quality level (fraction of the strongest corner)
    min_distance: int = 8  # px between corners
    block_size: int = 3
    noise_k: float | None = 2.5  # corner floor in units of the (correlated) noise's 99.9th-pct eigenvalue (null: off)
    noise_tile: int = 32  # px, tiles of the local noise estimate
    noise_corr_max: float = 25.0  # cap of the noise-correlation factor (above: the scene's texture, not noise)
    patch: int = 31  # ORB patch size (px); corners closer to the border are dropped
    ratio: float = 0.8  # Lowe ratio on Hamming distances
    max_hamming: int = 80  # of 256 bits
    ransac_px: float = 1.0
    lk_window: int = 41  # px, pyramidal Lucas-Kanade window (see the module docstring)
    lk_levels: int = 3
    lk_iters: int = 30  # LK termination: at most this many iterations per pyramid level ...
    lk_eps: float = 0.01  # ... or an update below this many px
    fb_px: float = 1.0  # forward-backward tracking error limit
    same_pose_px: float = 3.0
    seed: int = 0


@dataclass
class Features:
    xy: np.ndarray  # (N, 2) float32 pixel coordinates
    desc: np.ndarray  # (N, 32) uint8 ORB descriptors


@dataclass
class MatchStats:
    """What one image pair gave (counts are per pair)."""

    extracted: int  # points in the first image (with a descriptor)
    extracted_other: int
    matched: int  # ratio + mutual descriptor matches
    verified: int  # geometrically verified matches

    @property
    def success(self) -> float:
        """Verified matches / extracted points (0 when nothing was extracted)."""
        return self.verified / self.extracted if self.extracted else 0.0


_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)


@lru_cache(maxsize=8)
def _white_eigen(block_size: int, q: float, seed: int) -> tuple[float, float]:
    z = np.random.default_rng(seed).standard_normal((512, 512)).astype(np.float32)
    e = cv2.cornerMinEigenVal(z, int(block_size), ksize=3)[8:-8, 8:-8]
    return float(np.percentile(e, q)), float(np.median(e))


def noise_eigen_quantile(block_size: int, q: float = 99.9, seed: int = 0) -> float:
    """``q``-th percentile of ``cv2.cornerMinEigenVal`` (Sobel 3x3, float input) on unit-variance
    white Gaussian noise. Eigenvalues of the structure tensor are quadratic in the image, so for
    noise of sigma s the percentile is ``s^2`` times this (computed once, seeded: 512x512 samples)."""
    return _white_eigen(int(block_size), float(q), int(seed))[0]


def noise_eigen_median(block_size: int, seed: int = 0) -> float:
    """Median of ``cv2.cornerMinEigenVal`` on unit-variance white Gaussian noise (same sample)."""
    return _white_eigen(int(block_size), 99.9, int(seed))[1]


def _tile_median(a: np.ndarray, tile: int, step: int = 2) -> np.ndarray:
    """Median per ``tile`` x ``tile`` block on every ``step``-th pixel (partial blocks at the border dropped)."""
    h, w = a.shape
    th, tw = h // tile, w // tile
    b = a[: th * tile, : tw * tile].reshape(th, tile, tw, tile)[:, ::step, :, ::step].transpose(0, 2, 1, 3)
    return np.median(b.reshape(th, tw, -1), axis=2)


def _tile_noise(gray: np.ndarray, tile: int) -> tuple[np.ndarray, float, int]:
    """(per-tile Immerkaer sigma, its image-wide floor, tile size used); see :func:`local_noise`."""
    h, w = gray.shape
    r = np.abs(cv2.filter2D(gray.astype(np.float32), -1, _IMMERKAER))
    floor = 0.5 * np.sqrt(np.pi / 2.0) / 6.0 * float(cv2.mean(r[1:-1, 1:-1])[0])
    t = max(4, min(int(tile), h, w))
    sig = _tile_median(r, t) / (0.6745 * 6.0)
    return sig, floor, t


def local_noise(gray: np.ndarray, tile: int = 32) -> np.ndarray:
    """Per-pixel noise sigma (8-bit levels): Immerkaer's Laplacian-difference residual (CVIU 1996)
    per ``tile`` x ``tile`` block, robust to structure by its median (``sigma = median|r| /
    (0.6745 * 6)``, ``|N| = 6``) on every 2nd pixel, floored at half the image's mean-residual
    estimate (a tile clipped at black has a zero median but still sparse noise), up-sampled bilinearly.
    This is the sigma of the noise's *high-pass* part: exact for white noise, an under-estimate for
    spatially correlated noise (see :func:`noise_correlation`)."""
    h, w = gray.shape
    sig, floor, _ = _tile_noise(gray, tile)
    sig = np.maximum(sig, floor).astype(np.float32)
    return cv2.resize(sig, (w, h), interpolation=cv2.INTER_LINEAR)


def noise_correlation(eig: np.ndarray, sig: np.ndarray, floor: float, tile: int, block_size: int,
                      cap: float = 25.0) -> float:
    """How much more corner response the image's noise gives than white noise of the same
    Immerkaer sigma (in [1, ``cap``]; 1 for white noise).

    The median of ``cornerMinEigenVal`` over a tile is set by the noise (flat and edge pixels have a
    noise-sized minimum eigenvalue; corners are sparse), for any noise correlation, whereas the
    Immerkaer (high-pass) sigma misses the low-frequency part of correlated noise. So per tile
    ``median(eig) / sigma^2`` over the same ratio for white noise, and the median of that over the
    tiles with a resolved sigma (textured tiles are outvoted; every 4th pixel: the median over
    the tiles averages the sampling noise). Measured on 512x512 noise, sigma 8
    (floor / true 99.9th percentile with this factor, median-based): white 1.0x (factor 1.0),
    Gaussian-blurred 0.5 / 0.7 / 1.0 px 1.1 / 1.0 / 0.8x (factors 2.9 / 18 / 102), Bayer-mosaic
    noise demosaiced (``cv2.cvtColor``) G 1.0x (20), V = max channel 0.7x (4.7), JPEG q80 1.1x (6.0):
    the 99.9th / 50th percentile ratio of the response varies 4.9-7.7 with the correlation, the
    Immerkaer estimate alone misses by up to 150x. Measured on data: simulator (Bayer) 7.5-11.5,
    LOL 1.2-1.7 (its normal-light images 1.9-3.7), EuRoC 3.2-3.5. ``cap`` (25, just above demosaiced
    noise): a smooth random texture (noise blurred by 2 px, no sensor noise) is indistinguishable
    from strongly correlated noise by these statistics (c > 1000); sensor noise is correlated over
    the demosaicing / JPEG kernel only, so a larger factor is the scene's texture, not noise."""
    ok = sig > floor
    if not ok.any():
        return 1.0
    em = _tile_median(eig, tile, 4)
    ratio = em[ok] / np.square(sig[ok])
    return min(max(1.0, float(np.median(ratio)) / noise_eigen_median(block_size)), float(cap))


def noise_floor_mask(gray: np.ndarray, cfg: FeatureConfig) -> np.ndarray | None:
    """uint8 mask of pixels whose Shi-Tomasi response beats the local noise floor
    ``noise_k * c * s^2 * noise_eigen_quantile`` (s: :func:`local_noise`, c:
    :func:`noise_correlation`; None when ``noise_k`` is off)."""
    if not cfg.noise_k:
        return None
    h, w = gray.shape
    eig = cv2.cornerMinEigenVal(gray.astype(np.float32), cfg.block_size, ksize=3)
    sig, floor, t = _tile_noise(gray, cfg.noise_tile)
    c = noise_correlation(eig, sig, floor, t, cfg.block_size, cfg.noise_corr_max)
    s = cv2.resize(np.maximum(sig, floor).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    thr = cv2.multiply(cv2.multiply(s, s), float(cfg.noise_k * c * noise_eigen_quantile(cfg.block_size)))
    return (eig > thr).astype(np.uint8)


def corners(gray: np.ndarray, cfg: FeatureConfig | None = None) -> np.ndarray:
    """(N, 1, 2) float32 Shi-Tomasi corners of an 8-bit gray image above the noise floor (the front
    end's detector; ``max_corners`` strongest, ``min_distance`` apart, ``quality`` of the strongest)."""
    cfg = cfg or FeatureConfig()
    pts = cv2.goodFeaturesToTrack(gray, cfg.max_corners, cfg.quality, cfg.min_distance, blockSize=cfg.block_size,
                                  mask=noise_floor_mask(gray, cfg))
    return np.zeros((0, 1, 2), np.float32) if pts is None else pts


def gray_of(img: np.ndarray) -> np.ndarray:
    """8-bit gray image for the detector and tracker: a BGR image's Rec. 601 luma
    (``cv2.COLOR_BGR2GRAY``, what a camera driver's mono8 gives), a gray one as is. Not V = max
    channel: on demosaiced frames the max picks up every channel's (chroma) noise -- sim back-lit
    stretch, default: 86.9 -> 91.1 % LK success (dark 86.1 -> 86.3 %), see the module docstring."""
    a = np.asarray(img)
    if a.ndim == 3 and a.shape[2] == 3:
        return cv2.cvtColor(to_u8(a)[0], cv2.COLOR_BGR2GRAY)
    return luminance(a)


def detect(img: np.ndarray, cfg: FeatureConfig | None = None) -> Features:
    """Shi-Tomasi corners (noise floor) + upright ORB descriptors on the image's gray (:func:`gray_of`)."""
    cfg = cfg or FeatureConfig()
    gray = gray_of(img)
    pts = corners(gray, cfg)
    if pts is None or len(pts) == 0:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8))
    kps = cv2.KeyPoint.convert(pts.reshape(-1, 2), size=float(cfg.patch))
    orb = cv2.ORB_create(edgeThreshold=cfg.patch, patchSize=cfg.patch)
    kps, desc = orb.compute(gray, kps)
    if desc is None or len(kps) == 0:
        return Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8))
    return Features(cv2.KeyPoint.convert(kps).astype(np.float32), desc)


def match(a: Features, b: Features, cfg: FeatureConfig | None = None) -> np.ndarray:
    """(M, 2) index pairs (i in a, j in b): Hamming ratio test + mutual nearest neighbours."""
    cfg = cfg or FeatureConfig()
    if len(a.desc) < 2 or len(b.desc) < 2:
        return np.zeros((0, 2), np.int64)
    d_ab, n_ab = cv2.batchDistance(a.desc, b.desc, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
    _, n_ba = cv2.batchDistance(b.desc, a.desc, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=1)
    i = np.arange(len(a.desc))
    j = n_ab[:, 0]
    ok = (d_ab[:, 0] < cfg.ratio * d_ab[:, 1]) & (d_ab[:, 0] <= cfg.max_hamming) & (j >= 0)
    ok &= n_ba[np.clip(j, 0, None), 0] == i
    return np.stack([i[ok], j[ok]], axis=1).astype(np.int64)


def verify(a: Features, b: Features, pairs: np.ndarray, mode: Verify, cfg: FeatureConfig | None = None) -> np.ndarray:
    """Boolean mask over ``pairs``: geometrically consistent matches."""
    cfg = cfg or FeatureConfig()
    if len(pairs) == 0:
        return np.zeros(0, bool)
    pa, pb = a.xy[pairs[:, 0]], b.xy[pairs[:, 1]]
    if mode == "same_pose":
        return np.linalg.norm(pa - pb, axis=1) <= cfg.same_pose_px
    if len(pairs) < 8:
        return np.zeros(len(pairs), bool)
    cv2.setRNGSeed(cfg.seed)
    _, mask = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, cfg.ransac_px, 0.999, 2000)
    return np.zeros(len(pairs), bool) if mask is None else mask.ravel().astype(bool)


def track(img_a: np.ndarray, img_b: np.ndarray, cfg: FeatureConfig | None = None) -> MatchStats:
    """Consecutive frames: corners of ``img_a`` tracked into ``img_b`` with pyramidal Lucas-Kanade
    (forward-backward check ``fb_px``), then RANSAC fundamental-matrix inliers (the VINS front end)."""
    cfg = cfg or FeatureConfig()
    ga, gb = gray_of(img_a), gray_of(img_b)
    p0 = corners(ga, cfg)
    if len(p0) == 0:
        return MatchStats(0, 0, 0, 0)
    lk = {"winSize": (cfg.lk_window, cfg.lk_window), "maxLevel": cfg.lk_levels,
          "criteria": (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(cfg.lk_iters), float(cfg.lk_eps))}
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(ga, gb, p0, None, **lk)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(gb, ga, p1, None, **lk)
    fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb <= cfg.fb_px)
    a = Features(p0.reshape(-1, 2)[ok], np.zeros((int(ok.sum()), 0), np.uint8))
    b = Features(p1.reshape(-1, 2)[ok], a.desc)
    idx = np.arange(int(ok.sum()))
    inl = verify(a, b, np.stack([idx, idx], axis=1), "epipolar", cfg)
    return MatchStats(len(p0), len(p0), int(ok.sum()), int(inl.sum()))


def pair_stats(img_a: np.ndarray, img_b: np.ndarray, mode: Verify, cfg: FeatureConfig | None = None) -> MatchStats:
    """Extract, match and verify between two images (``mode``: same_pose or epipolar)."""
    cfg = cfg or FeatureConfig()
    fa, fb = detect(img_a, cfg), detect(img_b, cfg)
    pairs = match(fa, fb, cfg)
    ok = verify(fa, fb, pairs, mode, cfg)
    return MatchStats(len(fa.xy), len(fb.xy), len(pairs), int(ok.sum()))
