"""Low-light image enhancement (adaptive gamma, CLAHE and baselines) and its benchmark.

Modules: ``color`` (luminance in/out for gray and BGR, uint8 or float), ``gamma`` (AGCWD,
illumination-adaptive 2-D gamma), ``clahe``, ``baselines`` (HE, MSR, inverted-image dehaze),
``pipeline`` (``EnhanceConfig``, ``METHODS``, ``Enhancer``, ``enhance``), ``metrics`` (PSNR, SSIM,
CIEDE2000), ``features`` (the front end's corners, LK tracking, ORB twin matching), ``evaluate``
(benchmark loops), ``synth`` (derived dark / back-lit frames).
"""
