"""The enhancement pipeline: methods by name, one typed config, a stateful per-sequence enhancer.

The default (``"default"``) is the seed paper's chain, adaptive gamma followed by CLAHE
(Ma & Yao 2024), tuned for mine imagery:

1. white point: the 99.9th luminance percentile is stretched to full scale (a no-op when a lamp is
   in view, so lamps are never clipped by the stretch);
2. frame-adaptive gamma (:mod:`lvio.enhance.gamma`) with an exposure target: the global exponent
   ``g0`` makes the mean brightness ``gamma.target`` (0.6); a gamma never clips, so back-lit regions
   are compressed, not blown out. The per-pixel (illumination-adaptive) term of the 2-D gamma,
   ``g0 * base^((m - I)/m)``, is off in the default (``gamma.base`` 1): CLAHE's tiles already adapt
   locally, and the term lowered every LOL measure, cost time and gave fewer verified tracks per
   frame on the simulator (below); it stays available as ``gamma.base`` < 1 and as the ``gamma2d``
   method;
3. noise budget: the input noise is estimated (Immerkaer 1996) and ``g0`` raised until the noise
   lifted by the curve's slope at the mean level stays below ``gamma.max_noise`` (16 levels), so a
   noise-dominated frame is not amplified into fake corners (LOL's real low-light pairs lift 12-20
   levels of budget without reaching it; the simulator's dark stretch, sigma ~3.4, is capped);
4. CLAHE on the luminance (clip 1.0, 4x4 tiles) for local contrast, applied to a base layer
   (:func:`lvio.enhance.clahe.clahe_base_luma`, ``clahe.base_box`` 5): CLAHE maps the 5x5 box mean
   of the gamma stage's output and the detail (output minus mean) is added back at unit gain. The
   tiles still set each region's brightness and contrast, but fine structure and sensor noise keep
   the gamma curve's slope instead of each tile's CLAHE slope, and the tile histograms are those of
   the scene, not widened by its noise (a base/detail split as in local tone mapping; below);
5. temporal denoise (sequences only, :mod:`lvio.enhance.denoise`): a motion-adaptive recursive
   filter on the enhanced luminance (static weight 0.4, motion beyond 3 sigma), skipped when the
   frame's noise is below 8 levels; a single image (LOL) is unaffected.

Colour images: CIELAB L only (a, b kept), so chroma noise and colour casts of the dark image are not
amplified. Chosen from measurements on the 19 LOL pairs (PSNR/SSIM/Delta-E, verified twin matches)
and on the simulator's dark / back-lit frames (LK tracking success, :mod:`lvio.enhance.features`,
41x41 window), see the enhance-bench report: the white-point stretch (+1.5 dB), Lab instead of HSV-V
(+3 dB, SSIM +0.3), CLAHE clip 1.0 / 4x4 (clip 2 / 8x8 costs 0.7 dB and twin matches), no post-gamma
blur (it raises LOL SSIM 0.60 -> 0.75 but lowers LK tracking success on the simulator's frames), the
noise budget (sim dark stretch LK success 54 -> 71 %, LOL unchanged for budgets 12-25). The next two
paragraphs were measured with CLAHE on the gamma stage's output itself (``clahe.base_box`` 1). Per-pixel
term (``base`` 0.9, the previous default) vs none (1), same code, ``lvio enhance-bench`` 2026-12-18:
LOL 19.61 vs 20.00 dB, SSIM 0.596 vs 0.644, Delta-E 9.95 vs 9.70, verified twin matches 2058 vs
2164; simulator dark / back-lit stretch LK success (41x41, denoise weight 0.4) 90.9 / 93.9 % at
189 / 328 corners per frame (172 / 308 verified tracks) vs 90.6 / 92.8 % at 235 / 359 (213 / 333
verified); EuRoC 100 % either way; 0.9-1.4 ms more per 1280x720 frame (wall,
``default_local_ms`` in ``lvio bench enhance``, below). Denoise weight 0.4 (was 0.5): dark stretch
89.7 -> 90.6 % LK success at 176 -> 235 corners per frame (back-lit unaffected: its noise is below
8 levels; 0.3: 90.5 % at 333); every spatial filter tried lowered it. CLAHE clip 0.8 / 1.0 / 1.2 /
1.5 (4x4 tiles), LOL: 20.02 / 20.00 / 19.96 / 19.90 dB, Delta-E 9.69 / 9.70 / 9.72 / 9.77, verified
twin matches 2153 / 2164 / 2145 / 2114; tiles 2 / 3 / 6 / 8 at clip 1.0: 2180 / 2150 / 2151 / 2147.
CLAHE on the image itself cost twin matches against the gamma stage alone (2164 vs 2169; 3654
points against 3878 at 59.2 % success against 55.9 %): its per-tile slope amplifies noise and
flattens the rarer levels of a tile, and the detector's noise floor keeps fewer corners.

Base layer for CLAHE (``clahe.base_box``), 2026-12-18, LOL twin matches / PSNR / SSIM / Delta-E and
simulator dark / back-lit LK success (verified tracks per frame), with the temporal stage: none (1)
2164 / 20.00 / 0.644 / 9.70, 90.6 % (213) / 92.8 % (333); box 3x3 2276 / 20.05 / 0.652 / 9.67,
92.9 % (182) / 92.4 % (340); box 5x5 (default) 2282 / 20.04 / 0.661 / 9.65, 91.1 % (246) / 92.3 %
(356), EuRoC plain / derived dark / derived back-lit 100 % at 393 / 355 / 218 corners per frame;
box 7x7 2194 / 20.05 / 0.660 / 9.63, 89.9 % (243) / 91.7 % (320); Gaussian sigma 1 / 1.5
px 2233 / 2234 twin matches; box 5x5 with clip 0.8 / 1.2 2250 / 2289 at 20.27 / 19.77 dB (sim
success within 0.6 points of clip 1.0), with tiles 2 / 3 2287 / 2248 (back-lit 91.5 / 90.2 %);
half-resolution base (``pyrDown``, the tone offset up-sampled) 2197. CLAHE of the smoothed image
without adding the detail back is a post-gamma blur (LOL, Gaussian sigma 0.7 / 1 / 1.5 px: 2430 /
2483 / 1993 twin matches of 4463 / 6389 / 6157 points, SSIM 0.75-0.78: blurred noise makes
corners; not used, see above). The temporal stage skips more frames now: the noise it measures is
the gamma stage's, not CLAHE's amplified one (a lamp scene with uniform 0..12 noise: 5.2 levels
after the chain against 8.3 before).

LOL, the default against the other methods, ``lvio enhance-bench`` 2026-12-18 08:20: PSNR 20.04 dB
vs HE 16.82, MSR 18.28, dehaze 8.03, AGCWD 9.01, CLAHE 6.34, raw 5.64, the gamma stage alone
19.79, the 2-D gamma 19.40; SSIM 0.661 vs 0.457 / 0.538 / 0.380 / 0.295 / 0.238 / 0.134 / 0.653 /
0.648; Delta-E 9.65 vs 12.76 / 11.69 / 36.38 / 31.42 / 42.50 / 44.98 / 9.98 / 10.21; verified twin
matches 2282 (4021 points, 56.8 %) vs raw 1959 (3856, 50.8 %), CLAHE 1969 (3454, 57.0 %), AGCWD
1598 (3909, 40.9 %), MSR 2125 (4003, 53.1 %), the gamma stage alone 2169 (3878, 55.9 %), the 2-D
gamma alone 2166 (3898, 55.6 %).

The seed paper's ordering raw < Retinex < adaptive gamma < CLAHE < gamma + CLAHE (match success)
is not reproduced as a success-rate ordering on the simulator (same bench run): in the dark
stretch the noise-adaptive detector keeps only the strongest corners of frames it cannot lift
safely, so raw tracks 92.1 % of 28 corners per frame, MSR and HE 0 % of 1 (the noise they amplify
raises the floor above all structure), AGCWD 74.7 % of 146, the 2-D gamma 90.0 % of 32, the gamma
stage alone 89.5 % of 31, CLAHE 48.6 % of 8, gamma + CLAHE 85.6 % of 59 and the default (with its
temporal stage) 91.1 % of 271, i.e. 246 verified tracks per frame against raw's 26; back-lit: raw
89.8, MSR 92.3, AGCWD 90.4, the gamma stage alone 89.3, the 2-D gamma 90.0, CLAHE 94.0, gamma +
CLAHE (= default: noise below the temporal stage's 8 levels) 92.3 % (356 verified tracks per frame
against raw's 332).

Frame-to-frame consistency: :class:`Enhancer` smooths the global tone curve (in the log domain)
and the mean illumination with an exponential moving average (``temporal``), so a lamp entering
the view eases the frame to its new curve instead of making it jump.

Cost (1280x720 gray, ``lvio bench enhance``, shared 2-core machine): the default is the frame
statistics (every 4th row and column: white point, noise; a 160 px copy by 2x2 halvings for the
exposure, solved on a 1024-bin histogram), one ``cv2.LUT`` for the tone curve, the 5x5 box mean,
OpenCV's CLAHE of it, four saturating 8-bit passes for the detail and the temporal stage's noise
check, all in the caller's thread (OpenCV 5 spreads the whole-image calls over its own two threads;
the Python worker thread of :mod:`lvio.enhance.parallel` measured slower for them). Three runs,
2026-12-18 08:25-08:26, 1-minute load 1.3 (3-7 in the minutes before), wall-time medians of 200:
default 3.57 / 3.68 / 3.54 ms (p90 3.8-4.6) against plain OpenCV CLAHE 1.93 / 1.95 / 1.86 ms in the
same runs, 0.54 / 0.53 / 0.52x CLAHE's speed (1.85-1.89x its time); with the temporal stage on (a
noisy dark stream) 4.19 / 4.31 / 4.09 ms, 0.46 / 0.45 / 0.45x; with the per-pixel term
(``gamma.base`` 0.9) 4.59 / 4.68 / 4.43 ms, 0.42x. The base layer costs ~0.5 ms (box mean 0.19,
detail passes 0.18-0.25, CLAHE of the mean as of the image, 1.8 ms; interleaved, same load: default
3.42-3.46 ms, with ``clahe.base_box`` 1 2.82-2.84 ms, 1.88-1.93x against 1.55-1.59x CLAHE's time).
The default meets both targets (at most 5 ms, within 2x of CLAHE) without the temporal stage; with
it, under 5 ms but 2.2x CLAHE's time (0.53-0.54x, 1.85-1.89x, with CLAHE on the image itself,
2026-12-18 07:18). Two fused ``addWeighted`` passes for the detail measured slower (0.25 ms) than
the four saturating ones.

Methods (``METHODS``): ``raw``, ``he``, ``msr``, ``dehaze`` (inverted-image dark channel),
``agcwd`` (adaptive gamma alone, Huang 2013), ``gamma2d`` (the illumination-adaptive 2-D gamma
alone, ``gamma.local_base``), ``gamma`` (the default's gamma stage alone, an ablation), ``clahe``
(alone), ``gamma_clahe`` (the default without its temporal stage, an ablation: the paper's "gamma +
CLAHE"), ``default``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np
from lvio.enhance.baselines import dehaze_inverted_luma, msr_luma
from lvio.enhance.clahe import clahe_base_luma, clahe_luma
from lvio.enhance.color import Space, apply_on_luminance
from lvio.enhance.denoise import DenoiseState, TemporalDenoiseConfig, temporal_denoise
from lvio.enhance.gamma import GammaState, agcwd_lut, illumination_gamma_luma

from lvio.errors import ConfigError


@dataclass
class GammaConfig:
    """Adaptive gamma. ``target``: mean output brightness (0..1) the global exponent is solved for
    (null: the published form, no exposure term); ``base``: strength of the per-pixel
    (illumination-adaptive) term in the default chain -- 1: none, one frame-adaptive tone curve (the
    default, see the module docstring), 0.9: mild, 0.5: the published form; ``local_base``: the same
    for the ``gamma2d`` method (the illumination-adaptive 2-D gamma alone); ``width``: px across the
    down-sampled illumination copy; ``sigmas``: blur scales as fractions of the image width."""

    target: float | None = 0.6
    base: float = 1.0
    local_base: float = 0.9
    width: int = 160
    sigmas: list[float] = field(default_factory=lambda: [0.01, 0.04, 0.12])
    white_pct: float | None = 99.9  # stretch this luminance percentile to full scale first (null: off)
    min_g0: float = 0.15  # smallest global exponent: caps the lift of very dark frames
    max_noise: float | None = 16.0  # lifted-noise budget (8-bit levels at the mean level; null: no cap)


@dataclass
class ClaheConfig:
    """CLAHE: ``clip`` limit (OpenCV units, ~2-3) and ``tiles`` per side; ``base_box``: in the
    default chain, CLAHE maps the ``base_box`` x ``base_box`` mean (px, odd) of the gamma stage's
    output and the detail is added back at unit gain (1: CLAHE on the image itself; the ``clahe``
    method always is)."""

    clip: float = 1.0
    tiles: int = 4
    base_box: int = 5


@dataclass
class EnhanceConfig:
    """Everything ``lvio enhance`` can be told (``--set key=value``)."""

    method: str = "default"
    space: Space = "lab"  # colour: "lab" (CIELAB L; a, b kept) or "v" (HSV value, hue and saturation kept)
    # Gaussian sigma (px) after the gamma (0: off). 0.8 gives LOL SSIM 0.75 instead of 0.60, but costs
    # LK tracking in the simulator's dark stretch 70.9 -> 53.0 % success (blurred noise forms blob
    # corners that do not persist): off for the front end by default; ``denoise`` is temporal instead.
    denoise_sigma: float = 0.0
    gamma: GammaConfig = field(default_factory=GammaConfig)
    clahe: ClaheConfig = field(default_factory=ClaheConfig)
    denoise: TemporalDenoiseConfig = field(default_factory=TemporalDenoiseConfig)  # default only
    agcwd_alpha: float = 0.5  # AGCWD weighting exponent (Huang 2013 use 0.5)
    msr_sigmas: list[float] = field(default_factory=lambda: [15.0, 80.0, 250.0])  # px at 250 px width
    dehaze_omega: float = 0.8
    temporal: float = 0.3  # EMA weight of the newest frame's tone curve and mean illumination (1: none)


@dataclass
class EnhanceStats:
    """Health of one enhanced frame."""

    method: str
    mean_in: float  # mean luminance 0..1 (every 8th row of a large frame)
    mean_out: float
    ms: float
    gamma: GammaState | None = None
    denoise: DenoiseState | None = None


LumaFn = Callable[[np.ndarray, EnhanceConfig, "Enhancer"], np.ndarray]


def _raw(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer) -> np.ndarray:
    return v


def _he(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer) -> np.ndarray:
    return cv2.equalizeHist(v)


def _msr(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer) -> np.ndarray:
    return msr_luma(v, tuple(cfg.msr_sigmas))


def _dehaze(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer) -> np.ndarray:
    return dehaze_inverted_luma(v, cfg.dehaze_omega)


def _agcwd(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer) -> np.ndarray:
    return cv2.LUT(v, agcwd_lut(v, cfg.agcwd_alpha))


def _gamma(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer, base: float | None = None) -> np.ndarray:
    g = cfg.gamma
    out, st.last_gamma = illumination_gamma_luma(v, g.base if base is None else base, g.target, g.width,
                                                 tuple(g.sigmas), g.white_pct, st.smooth, g.min_g0, g.max_noise)
    if cfg.denoise_sigma > 0:
        k = max(3, 2 * int(np.ceil(2.0 * cfg.denoise_sigma)) - 1)  # 3x3 up to sigma 1, 5x5 to 1.5, ...
        out = cv2.GaussianBlur(out, (k, k), cfg.denoise_sigma)
    return out


def _gamma2d(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer) -> np.ndarray:
    return _gamma(v, cfg, st, cfg.gamma.local_base)


def _clahe(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer) -> np.ndarray:
    return clahe_luma(v, cfg.clahe.clip, cfg.clahe.tiles)


def _gamma_clahe(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer) -> np.ndarray:
    c = cfg.clahe
    return clahe_base_luma(_gamma(v, cfg, st), c.clip, c.tiles, c.base_box)


def _default(v: np.ndarray, cfg: EnhanceConfig, st: Enhancer) -> np.ndarray:
    out, st._history, st.last_denoise = temporal_denoise(_gamma_clahe(v, cfg, st), st._history, cfg.denoise)
    return out


# name -> (luminance function, one-line summary)
METHODS: dict[str, tuple[LumaFn, str]] = {
    "raw": (_raw, "no enhancement"),
    "he": (_he, "global histogram equalisation"),
    "msr": (_msr, "multi-scale Retinex (Jobson 1997)"),
    "dehaze": (_dehaze, "dark-channel dehaze of the inverted image (Dong 2011)"),
    "agcwd": (_agcwd, "adaptive gamma alone: weighting distribution (Huang 2013)"),
    "gamma2d": (_gamma2d, "illumination-adaptive 2-D gamma alone (per-pixel exponent, gamma.local_base)"),
    "gamma": (_gamma, "the default's adaptive gamma stage alone (ablation)"),
    "clahe": (_clahe, "CLAHE alone"),
    "gamma_clahe": (_gamma_clahe, "adaptive gamma + CLAHE, no temporal stage (ablation)"),
    "default": (_default, "adaptive gamma + CLAHE + temporal denoise (lvio default)"),
}


def _mean(lum: np.ndarray) -> float:
    """Mean level in [0, 1] (health data): over every 8th row of a large image."""
    return cv2.mean(lum[::8] if lum.size > 65536 else lum)[0] / 255.0


class Enhancer:
    """Enhance a stream of frames with one method; keeps the temporal state and the last stats."""

    def __init__(self, cfg: EnhanceConfig | None = None, method: str | None = None):
        self.cfg = cfg or EnhanceConfig()
        self.method = method or self.cfg.method
        if self.method not in METHODS:
            raise ConfigError(f"unknown enhancement method {self.method!r}", "method", f"choose from {list(METHODS)}")
        self._ema: dict[str, np.ndarray] = {}
        self.last_gamma: GammaState | None = None
        self.last_denoise: DenoiseState | None = None
        self._history: np.ndarray | None = None  # temporal denoise state (8-bit luminance)
        self.stats: EnhanceStats | None = None

    def smooth(self, name: str, value: np.ndarray) -> np.ndarray:
        """Exponential moving average of a per-frame quantity (weight ``cfg.temporal`` on the newest)."""
        w = float(np.clip(self.cfg.temporal, 0.0, 1.0))
        prev = self._ema.get(name)
        if prev is not None and w < 1.0 and np.shape(prev) == np.shape(value):
            value = (1.0 - w) * prev + w * value
        self._ema[name] = value
        return value

    def reset(self) -> None:
        self._ema.clear()
        self._history = None

    def __call__(self, img: np.ndarray) -> np.ndarray:
        t0 = time.perf_counter()
        fn = METHODS[self.method][0]
        seen: dict[str, float] = {}

        def op(v: np.ndarray) -> np.ndarray:
            out = fn(v, self.cfg, self)
            seen["in"], seen["out"] = _mean(v), _mean(out)
            return out

        self.last_gamma, self.last_denoise = None, None
        out = apply_on_luminance(img, op, self.cfg.space)
        self.stats = EnhanceStats(self.method, seen["in"], seen["out"], 1e3 * (time.perf_counter() - t0),
                                  self.last_gamma, self.last_denoise)
        return out


def enhance(img: np.ndarray, method: str = "default", cfg: EnhanceConfig | None = None) -> np.ndarray:
    """Enhance one image (gray or BGR, uint8 or float in [0, 1]) with the named method."""
    return Enhancer(cfg, method)(img)
