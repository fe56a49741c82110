"""Benchmark ``enhance``: ms per 1280x720 gray frame, lvio's default vs plain OpenCV CLAHE.

The frame is synthesised (seeded): a textured roadway-like scene, dark (mean 35/255, median 34)
with a lamp and sensor noise. Each repetition times the default pipeline (``Enhancer()``:
frame-adaptive gamma + CLAHE; its temporal denoise skips this frame: noise 6.1 < 8 levels after
the tone curve), the default with the temporal stage forced on (``default_denoised``: the cost on a
noisy dark stream), its gamma stage alone, the default with the per-pixel (illumination-adaptive)
gamma term switched on (``default_local``: ``gamma.base`` = ``gamma.local_base``, 0.9) and a bare
``cv2.createCLAHE(2.0, (8, 8)).apply`` back to back, so all five see the same machine load; the
ratio is reported via ``Measure.peer`` (> 1: faster than the peer; the target is default within 2x
of CLAHE, i.e. ratio >= 0.5, and <= 5 ms). The default and CLAHE use OpenCV's two threads;
``default_local`` also the enhancement worker thread (:mod:`lvio.enhance.parallel`). ``*_cpu``
measures use process CPU time (all threads), which a loaded machine disturbs less than wall time;
CPU time that the two cores spend waiting on each other counts in neither.

Measured on the shared 2-core machine (numbers and load in :mod:`lvio.enhance.pipeline`): the
default's own CLAHE pass (clip 1, 4x4 tiles, on the 5x5 box mean of the gamma stage's output)
costs the same as the peer's, ~3.6-3.7 ms of CPU time, 55-57 % of the default's (6.5-6.6 ms).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from lvio.tools.bench import BenchContext, Measure


def synth_frame(seed: int = 0, width: int = 1280, height: int = 720) -> np.ndarray:
    from lvio.enhance.synth import add_lamp, darken

    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    tex = 120 + 60 * np.sin(x / 29.0) * np.cos(y / 17.0) + 30 * np.sin((x + 2 * y) / 71.0)
    tex += cv2.GaussianBlur(rng.normal(0, 40, (height, width)).astype(np.float32), (0, 0), 2.0)
    base = np.clip(tex, 0, 255).astype(np.uint8)
    return add_lamp(darken(base, gain=0.05, seed=seed), center=(0.8, 0.3), radius=0.02)


def run(ctx: BenchContext) -> list[Measure]:
    from lvio.enhance.pipeline import EnhanceConfig, Enhancer

    img = synth_frame(ctx.seed)
    enh, gam = Enhancer(), Enhancer(EnhanceConfig(method="gamma"))
    forced = EnhanceConfig()
    forced.denoise.min_noise = 0.0
    den = Enhancer(forced)
    local = EnhanceConfig()
    local.gamma.base = local.gamma.local_base  # the per-pixel (illumination-adaptive) term switched on
    loc = Enhancer(local)
    cl = cv2.createCLAHE(2.0, (8, 8))
    fns = {"default": lambda: enh(img), "default_denoised": lambda: den(img), "gamma_stage": lambda: gam(img),
           "default_local": lambda: loc(img), "clahe_cv": lambda: cl.apply(img)}
    for f in fns.values():  # warm-up (allocations, thread pool)
        f()
    wall = {k: [] for k in fns}
    cpu = {k: [] for k in fns}
    for _ in range(30 if ctx.quick else 200):
        for k, f in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            f()
            wall[k].append(1e3 * (time.perf_counter() - t0))
            cpu[k].append(1e3 * (time.process_time() - c0))
    extra = {"frame": "1280x720 gray, synthetic dark + lamp", "mean_in": float(img.mean())}
    return [
        Measure("default_ms", wall["default"], "ms", peer="clahe_cv_ms", extra=extra),
        Measure("default_denoised_ms", wall["default_denoised"], "ms", peer="clahe_cv_ms"),
        Measure("gamma_stage_ms", wall["gamma_stage"], "ms", peer="clahe_cv_ms"),
        Measure("default_local_ms", wall["default_local"], "ms", peer="clahe_cv_ms"),
        Measure("clahe_cv_ms", wall["clahe_cv"], "ms"),
        Measure("default_cpu_ms", cpu["default"], "ms", peer="clahe_cv_cpu_ms"),
        Measure("default_denoised_cpu_ms", cpu["default_denoised"], "ms", peer="clahe_cv_cpu_ms"),
        Measure("clahe_cv_cpu_ms", cpu["clahe_cv"], "ms"),
    ]
