"""Enhancement methods on synthetic images with known properties."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from lvio.enhance import gamma as G
from lvio.enhance.color import apply_on_luminance
from lvio.enhance.pipeline import METHODS, EnhanceConfig, Enhancer, enhance
from lvio.enhance.synth import add_lamp, darken

from lvio.errors import ConfigError, DataError

ALL = list(METHODS)


def gradient(h: int = 64, w: int = 256) -> np.ndarray:
    return np.tile(np.arange(w, dtype=np.uint8), (h, 1))


def lamp_scene(seed: int = 0) -> np.ndarray:
    """Dark textured room (mean ~10/255) with a saturating lamp at the right."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:180, 0:320].astype(np.float32)
    tex = 110 + 50 * np.sin(x / 7.0) * np.cos(y / 5.0) + rng.normal(0, 5, x.shape)
    return add_lamp(darken(np.clip(tex, 0, 255).astype(np.uint8), gain=0.005, seed=seed), (0.85, 0.4), 0.03, 0.5)


def colour_scene() -> np.ndarray:
    rng = np.random.default_rng(1)
    img = np.zeros((96, 128, 3), np.uint8)
    img[:, :64] = (20, 40, 60)  # dark orange-ish (BGR)
    img[:, 64:] = (50, 15, 10)  # dark blue
    return cv2.add(img, rng.integers(0, 4, img.shape, dtype=np.uint8))


@pytest.mark.parametrize("method", ALL)
@pytest.mark.parametrize("as_float", [False, True])
@pytest.mark.parametrize("colour", [False, True])
def test_dtype_shape_range(method, as_float, colour):
    img = lamp_scene()
    if colour:
        img = cv2.merge([img, cv2.add(img, 5), img])
    if as_float:
        img = img.astype(np.float32) / 255.0
    out = enhance(img, method)
    assert out.shape == img.shape
    assert out.dtype == (np.float32 if as_float else np.uint8)
    assert np.isfinite(out).all()
    assert out.min() >= 0 and out.max() <= (1.0 if as_float else 255)


@pytest.mark.parametrize("method", ALL)
@pytest.mark.parametrize("level", [0, 128, 255])
def test_constant_images_no_nan(method, level):
    for img in (np.full((40, 60), level, np.uint8), np.full((40, 60, 3), level, np.uint8),
                np.full((40, 60), level / 255.0, np.float64)):
        out = enhance(img, method)
        assert np.isfinite(out).all()
        assert float(np.ptp(out)) <= (1.0 / 255.0 if out.dtype == np.float32 else 1.0)  # stays constant
    if level == 0 and "clahe" not in method and method != "default":  # CLAHE shifts flat tiles
        assert enhance(np.zeros((40, 60), np.uint8), method).max() <= 110  # gamma: noise-floor level


@pytest.mark.parametrize("method", ["raw", "he", "agcwd"])
def test_global_tone_curves_monotonic(method):
    out = enhance(gradient(), method).astype(int)
    assert (np.diff(out, axis=1) >= 0).all()


def test_agcwd_curve_brightens_dark_histogram():
    dark = (gradient() // 4).astype(np.uint8)  # 0..63
    lut = G.agcwd_lut(dark)
    assert (np.diff(lut.astype(int)) >= 0).all()
    assert lut[32] > 32 and lut[0] == 0


def test_gamma_pointwise_monotonic_and_fast_path_matches_exact():
    img = lamp_scene()
    illum, small = G.illumination(img)
    g, st = G.gamma_map(illum, 0.9, 0.6, small=small)
    fast = G.apply_gamma_map(img, g, 200.0)
    exact = G.apply_gamma_map(img, g, 200.0, max_err=0.0)
    assert np.abs(fast.astype(int) - exact.astype(int)).max() <= 1
    brighter = cv2.add(img, 10)
    assert (G.apply_gamma_map(brighter, g, 200.0, max_err=0.0) >= exact).all()  # same g: monotone in x
    ramp = G.gamma_lut(st.g0, 200.0).astype(int)
    assert (np.diff(ramp) >= 0).all() and ramp[200] == 255


def test_gamma_exposure_target_is_met():
    img = (gradient(64, 256) // 8).astype(np.uint8)  # mean ~15/255
    out, st = G.illumination_gamma_luma(img, base=1.0, target=0.5)
    assert abs(out.mean() / 255.0 - 0.5) < 0.03
    assert 0.15 <= st.g0 <= 1.0


def test_default_lifts_dark_without_blowing_out_the_lamp():
    img = lamp_scene()
    out = enhance(img, "default")
    dark = np.s_[:, :150]  # far from the lamp
    assert img[dark].mean() < 20 and out[dark].mean() > 4 * img[dark].mean()
    halo = np.s_[40:120, 200:320]
    sat_in, sat_out = (img[halo] >= 250).mean(), (out[halo] >= 250).mean()
    he_sat = (enhance(img, "he")[halo] >= 250).mean()
    assert sat_out <= sat_in + 0.05  # the lamp's halo is not newly clipped
    assert sat_out < he_sat  # unlike global histogram equalisation


def test_colour_preserved_v_keeps_hue_lab_keeps_ab():
    img = colour_scene()
    cfg = EnhanceConfig(space="v")
    out = Enhancer(cfg)(img)
    h_in = cv2.cvtColor(img, cv2.COLOR_BGR2HSV_FULL)[..., 0].astype(int)
    h_out = cv2.cvtColor(out, cv2.COLOR_BGR2HSV_FULL)[..., 0].astype(int)
    dh = np.abs((h_in - h_out + 128) % 256 - 128)
    assert np.median(dh) <= 3 and out.mean() > 2 * img.mean()
    out_lab = Enhancer(EnhanceConfig(space="lab"))(img)
    ab_in = cv2.cvtColor(img, cv2.COLOR_BGR2Lab)[..., 1:].astype(int)
    ab_out = cv2.cvtColor(out_lab, cv2.COLOR_BGR2Lab)[..., 1:].astype(int)
    assert np.median(np.abs(ab_in - ab_out)) <= 2


def test_gray_as_three_channels_matches_gray():
    g = lamp_scene()
    c = cv2.merge([g, g, g])
    out_g = enhance(g, "default", EnhanceConfig(space="v"))
    out_c = enhance(c, "default", EnhanceConfig(space="v"))
    assert np.array_equal(out_c[..., 0], out_g) and np.array_equal(out_c[..., 2], out_g)


def test_temporal_smoothing_damps_a_lamp_entering_view():
    """A lamp switching on must not make the rest of the frame jump (the tone curve is smoothed)."""
    base = lamp_scene(0)
    no_lamp = cv2.add(darken(np.full_like(base, 110), gain=0.005, seed=0), base // 2)  # textured, dark
    with_lamp = no_lamp.copy()
    with_lamp[20:120, 220:300] = 255  # a lamp switched on (no halo: the rest of the input is unchanged)
    frames = [no_lamp] * 6 + [with_lamp] * 12
    dark = np.s_[:, :150]
    out = {}
    for w in (1.0, 0.3):
        enh = Enhancer(EnhanceConfig(temporal=w))
        out[w] = [float(enh(f)[dark].mean()) for f in frames]
        assert abs(out[w][4] - out[w][5]) < 0.5  # steady input: steady output
    jump = {w: abs(m[6] - m[5]) for w, m in out.items()}
    assert jump[1.0] > 2.0 and jump[0.3] < 0.5 * jump[1.0]
    assert abs(out[0.3][-1] - out[1.0][-1]) < 0.1 * out[1.0][-1]  # and it converges to the same look


def test_errors_name_the_problem():
    with pytest.raises(ConfigError, match="unknown enhancement method"):
        Enhancer(method="nope")
    with pytest.raises(DataError, match="dtype"):
        enhance(np.zeros((4, 4), np.int32))
    with pytest.raises(DataError, match="shape"):
        enhance(np.zeros((4, 4, 5), np.uint8))


def test_apply_on_luminance_black_pixels_get_gray():
    img = np.zeros((4, 4, 3), np.uint8)
    out = apply_on_luminance(img, lambda v: np.full_like(v, 40), "v")
    assert (out == 40).all()


def test_noise_estimate_and_noise_budget():
    rng = np.random.default_rng(4)
    flat = np.full((360, 640), 60.0)
    for sigma in (1.0, 3.0, 6.0):
        noisy = np.clip(np.round(flat + rng.normal(0, sigma, flat.shape)), 0, 255).astype(np.uint8)
        assert G.noise_sigma(noisy) == pytest.approx(sigma, rel=0.15)
    g0 = G.noise_capped_g0(0.2, 5 / 255, 60.0, 3.4, 16.0)
    assert 0.2 < g0 <= 1.0
    w = 60 / 255
    assert 3.4 * g0 * ((5 / 255) / w) ** (g0 - 1) / w <= 16.0 + 1e-6  # budget met
    assert G.noise_capped_g0(0.2, 5 / 255, 60.0, 0.1, 16.0) == 0.2  # clean input: no cap
    # a dark noisy frame is lifted less than a dark clean one of the same brightness
    y, x = np.mgrid[0:180, 0:320].astype(np.float32)
    scene = 6 + 4 * np.sin(x / 9.0) * np.cos(y / 7.0)
    clean = np.clip(np.round(scene), 0, 255).astype(np.uint8)
    noisy = np.clip(np.round(scene + rng.normal(0, 3.0, scene.shape)), 0, 255).astype(np.uint8)
    enh_c, enh_n = Enhancer(), Enhancer()
    out_c, out_n = enh_c(clean), enh_n(noisy)
    assert not enh_c.stats.gamma.noise_capped and enh_n.stats.gamma.noise_capped
    assert out_n.mean() < out_c.mean()


def test_temporal_denoise_averages_static_noise_and_follows_motion():
    from lvio.enhance.denoise import TemporalDenoiseConfig, temporal_denoise

    rng = np.random.default_rng(7)
    y, x = np.mgrid[0:120, 0:200].astype(np.float32)
    clean = 100 + 40 * np.sin(x / 6.0) * np.cos(y / 5.0)
    cfg = TemporalDenoiseConfig()  # weight 0.5: static noise variance x 1/3
    hist, errs = None, []
    for k in range(8):
        scene = clean.copy()
        scene[:, 20 * k + 10: 20 * k + 30] = 230  # a bright bar moving 20 px per frame
        frame = np.clip(np.round(scene + rng.normal(0, 12, scene.shape)), 0, 255).astype(np.uint8)
        out, hist, st = temporal_denoise(frame, hist, cfg)
        bar = np.s_[:, 20 * k + 10: 20 * k + 30]
        static = np.s_[:, 180:]
        errs.append((np.std(out[static] - clean[static]), np.std(frame[static] - clean[static]),
                     float(np.abs(out[bar].astype(float) - 230).mean())))
    assert st.applied and 11 < st.noise < 14
    sd_out, sd_in, bar_err = errs[-1]
    assert sd_out < 0.7 * sd_in  # static noise averaged away (theory: 1/sqrt(3) = 0.58)
    assert bar_err < 15  # the moving bar is at its new place (a ghost would leave it ~ 65 levels off)
    clean_u8 = np.clip(np.round(clean), 0, 255).astype(np.uint8)
    out, _, st = temporal_denoise(clean_u8, clean_u8.astype(np.float32), cfg)
    assert not st.applied and out is clean_u8  # below min_noise: skipped


def test_default_on_one_frame_is_gamma_clahe_and_sequences_get_denoised():
    img = lamp_scene()
    assert np.array_equal(enhance(img, "default"), enhance(img, "gamma_clahe"))  # a single image: no history
    enh = Enhancer()
    rng = np.random.default_rng(8)
    # static, noisy (sigma ~9 input levels: ~11 after the chain; CLAHE on the base layer leaves the noise at
    # the gamma stage's slope, so the 0..12 noise used before now stays below the stage's 8 levels)
    frames = [cv2.add(img, rng.integers(0, 32, img.shape, dtype=np.uint8)) for _ in range(5)]
    outs = [enh(f).astype(float) for f in frames]
    assert enh.stats.denoise.applied and enh.stats.denoise.noise >= 8 and enh.stats.denoise.static_fraction > 0.5
    ref = Enhancer(method="gamma_clahe")
    plain = [ref(f).astype(float) for f in frames]
    assert ref.stats.denoise is None
    assert np.std(outs[-1] - outs[-2]) < 0.8 * np.std(plain[-1] - plain[-2])  # less frame-to-frame noise


def test_row_bands_match_one_band_and_denoise_is_the_exact_filter():
    """The 2-band (threaded) gamma interpolation gives the same bytes as one band, and so does the
    denoise with OpenCV on one thread; the 8-bit recursive filter is the real-valued one to within
    its single rounding."""
    from lvio.enhance.denoise import TemporalDenoiseConfig, temporal_denoise
    from lvio.enhance.parallel import n_bands

    rng = np.random.default_rng(11)
    big = cv2.resize(lamp_scene(), (1280, 720), interpolation=cv2.INTER_LINEAR)  # >= 2^17 px: 2 bands
    prev = np.clip(big.astype(int) + rng.normal(0, 20, big.shape), 0, 255).astype(np.uint8)
    illum, small = G.illumination(big)
    g, _ = G.gamma_map(illum, 0.9, 0.6, small=small)
    cfg = TemporalDenoiseConfig()
    n = cv2.getNumThreads()
    try:
        cv2.setNumThreads(max(n, 2))
        assert n_bands(*big.shape) == 2
        two = (G.apply_gamma_map(big, g, 200.0, max_err=2.0), temporal_denoise(big, prev, cfg, sigma=9.0))
        cv2.setNumThreads(1)
        assert n_bands(*big.shape) == 1
        one = (G.apply_gamma_map(big, g, 200.0, max_err=2.0), temporal_denoise(big, prev, cfg, sigma=9.0))
    finally:
        cv2.setNumThreads(n)
    assert np.array_equal(two[0], one[0]) and np.array_equal(two[1][0], one[1][0])
    assert two[1][2] == one[1][2]  # same static fraction
    x, p = big.astype(float), prev.astype(float)
    ks = cfg.motion_k * 9.0
    kappa = cfg.weight + (1 - cfg.weight) * np.clip((np.abs(x - p) - ks) / ks, 0, 1)
    assert np.abs(two[1][0] - (p + kappa * (x - p))).max() <= 0.5 + 1e-9


def test_area_resize_matches_one_step_inter_area():
    img = cv2.resize(lamp_scene(), (1280, 720), interpolation=cv2.INTER_LINEAR)
    for size in ((160, 90), (100, 60)):  # power-of-two ratio (halvings) and not (one step)
        ref = cv2.resize(img, size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        out = G.area_resize(img, *size)
        assert out.shape == ref.shape and out.dtype == np.float32
        assert np.abs(out - ref).max() <= 1.01 / 255.0 and abs(float(out.mean() - ref.mean())) < 0.3 / 255.0


def test_upsample_rows_are_the_rows_of_one_resize():
    """Band-wise up-sampling of the 2-D gamma's weight gives the bytes of one full cv2.resize."""
    rng = np.random.default_rng(3)
    for w, h, sw in ((1280, 720, 160), (640, 360, 160), (752, 480, 160), (600, 400, 160)):
        small = cv2.GaussianBlur(rng.integers(0, 256, (round(h * sw / w), sw)).astype(np.uint8), (0, 0), 2.0)
        ref = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        for a, b in ((0, h // 2), (h // 2, h), (0, h), (7, h // 3 + 5)):
            assert np.array_equal(G.upsample_rows(small, w, h, slice(a, b)), ref[a:b]), (w, h, a, b)


def test_exposure_exponent_from_histogram_matches_the_pixel_mean():
    rng = np.random.default_rng(4)
    small = np.clip(rng.gamma(2.0, 0.07, (90, 160)), 0, 1).astype(np.float32)  # dark (mean ~0.14), skewed
    local = np.exp(rng.normal(0, 0.03, small.shape)).astype(np.float32)
    for loc in (None, local):
        g0 = G.exposure_exponent(small, loc, 0.6, 0.5)
        lx = np.log(np.maximum(small, 0.5 / 255.0)) * (1.0 if loc is None else loc)
        assert 0.15 < g0 < 1.0 and abs(float(np.mean(np.exp(g0 * lx))) - 0.6) < 2e-3


def test_global_gamma_is_one_table():
    """base 1 (no per-pixel term): one tone curve applied by one table look-up."""
    big = cv2.resize(lamp_scene(), (1280, 720), interpolation=cv2.INTER_LINEAR)
    out, st = G.illumination_gamma_luma(big, base=1.0, target=0.6, white_pct=99.9)
    assert st.gamma_min == st.gamma_max == pytest.approx(st.g0, rel=1e-6)
    lut = G.gamma_lut(st.g0, st.white)
    assert np.abs(out.astype(int) - cv2.LUT(big, lut)).max() <= 1  # the curve is rounded once either way
    assert len(np.unique(out[big == 40])) == 1  # one level in, one level out: no per-pixel term


def test_default_gamma_is_frame_global_and_gamma2d_is_per_pixel():
    img = lamp_scene()
    glob, local = Enhancer(), Enhancer(method="gamma2d")
    glob(img), local(img)
    g, loc = glob.stats.gamma, local.stats.gamma
    assert g.gamma_min == pytest.approx(g.gamma_max, rel=1e-6) == pytest.approx(g.g0, rel=1e-6)
    assert loc.gamma_min < loc.g0 < loc.gamma_max  # darker surroundings get a smaller exponent (more lift)


def test_clahe_base_layer_is_clahe_of_the_mean_plus_detail():
    """The default's CLAHE stage: CLAHE of the 5x5 box mean plus the detail at unit gain, saturated
    exactly (the two 8-bit saturating steps equal the int16 sum); box 1 is plain CLAHE."""
    from lvio.enhance.clahe import clahe_base_luma, clahe_luma

    img = lamp_scene()
    rng = np.random.default_rng(3)
    img = cv2.add(cv2.multiply(img, 8), rng.integers(0, 40, img.shape, dtype=np.uint8))  # bright, noisy, clipped lamp
    base = cv2.blur(img, (5, 5))
    ref = np.clip(clahe_luma(base, 1.0, 4).astype(int) + img.astype(int) - base.astype(int), 0, 255)
    assert np.array_equal(clahe_base_luma(img, 1.0, 4, 5), ref.astype(np.uint8))
    assert np.array_equal(clahe_base_luma(img, 1.0, 4, 1), clahe_luma(img, 1.0, 4))
    cfg = EnhanceConfig()
    cfg.clahe.base_box = 1
    assert not np.array_equal(enhance(img, "gamma_clahe"), enhance(img, "gamma_clahe", cfg))
