"""Quality metrics against published values and reference implementations; feature matching."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from lvio.enhance import metrics as M
from lvio.enhance.features import FeatureConfig, detect, match, pair_stats

# Sharma, Wu, Dalal (2005), Table 1: (Lab1, Lab2, Delta-E 2000)
SHARMA = [
    ((50.0, 2.6772, -79.7751), (50.0, 0.0, -82.7485), 2.0425),
    ((50.0, 3.1571, -77.2803), (50.0, 0.0, -82.7485), 2.8615),
    ((50.0, 2.8361, -74.0200), (50.0, 0.0, -82.7485), 3.4412),
    ((50.0, 0.0, 0.0), (50.0, -1.0, 2.0), 2.3669),
    ((50.0, 2.5, 0.0), (73.0, 25.0, -18.0), 27.1492),
    ((50.0, 2.5, 0.0), (61.0, -5.0, 29.0), 22.8977),
    ((50.0, 2.5, 0.0), (56.0, -27.0, -3.0), 31.9030),
    ((50.0, 2.5, 0.0), (58.0, 24.0, 15.0), 19.4535),
]


def test_ciede2000_matches_sharma_table():
    lab1 = np.array([r[0] for r in SHARMA])
    lab2 = np.array([r[1] for r in SHARMA])
    np.testing.assert_allclose(M.ciede2000(lab1, lab2), [r[2] for r in SHARMA], atol=1e-4)
    np.testing.assert_allclose(M.ciede2000(lab2, lab1), [r[2] for r in SHARMA], atol=1e-4)  # symmetric


def _noisy_pair(seed: int = 0):
    rng = np.random.default_rng(seed)
    a = cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3)).astype(np.uint8), (0, 0), 3)
    a = cv2.normalize(a, None, 0, 255, cv2.NORM_MINMAX)
    b = np.clip(a.astype(int) + rng.normal(0, 12, a.shape), 0, 255).astype(np.uint8)
    return a, b


def test_psnr_known_value_and_identity():
    a, _ = _noisy_pair()
    b = cv2.add(a, 10) if a.max() < 245 else np.clip(a.astype(int) + 10, 0, 255).astype(np.uint8)
    mse = np.mean((a.astype(float) - b) ** 2)
    assert M.psnr(b, a) == pytest.approx(10 * np.log10(255**2 / mse))
    assert M.psnr(a, a) == float("inf")
    assert M.ssim(a, a) == pytest.approx(1.0)
    assert M.delta_e(a, a) == pytest.approx(0.0, abs=1e-6)


def test_ssim_and_delta_e_agree_with_scikit_image():
    sk_metrics = pytest.importorskip("skimage.metrics")
    sk_color = pytest.importorskip("skimage.color")
    a, b = _noisy_pair(1)
    ref = sk_metrics.structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                           data_range=255, channel_axis=2)
    assert M.ssim(b, a) == pytest.approx(ref, abs=0.01)  # differ only at the 5-px border
    g1, g2 = a[..., 0], b[..., 0]
    ref_g = sk_metrics.structural_similarity(g1, g2, gaussian_weights=True, sigma=1.5,
                                             use_sample_covariance=False, data_range=255)
    assert M.ssim(g2, g1) == pytest.approx(ref_g, abs=0.01)
    lab_a, lab_b = sk_color.rgb2lab(a[..., ::-1]), sk_color.rgb2lab(b[..., ::-1])
    np.testing.assert_allclose(M.ciede2000(lab_a, lab_b), sk_color.deltaE_ciede2000(lab_a, lab_b), atol=1e-6)
    ref_de = float(sk_color.deltaE_ciede2000(lab_a, lab_b).mean())
    assert M.delta_e(b, a) == pytest.approx(ref_de, rel=0.02)  # OpenCV's Lab vs scikit-image's


def test_metrics_rank_a_better_image_higher():
    a, b = _noisy_pair(2)
    c = np.clip(a.astype(int) + np.random.default_rng(3).normal(0, 4, a.shape), 0, 255).astype(np.uint8)
    assert M.psnr(c, a) > M.psnr(b, a)
    assert M.ssim(c, a) > M.ssim(b, a)
    assert M.delta_e(c, a) < M.delta_e(b, a)
    with pytest.raises(Exception, match="sizes differ"):
        M.psnr(a, a[:10])


def _texture(seed: int = 0, shape=(240, 320)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, shape).astype(np.uint8), (0, 0), 2.0)
    return cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)


def test_same_pose_matching_verifies_twins_and_rejects_shifts():
    img = _texture()
    s = pair_stats(img, img, "same_pose")
    assert s.extracted > 200 and s.verified >= 0.95 * s.extracted
    shifted = np.roll(img, 12, axis=1)
    s2 = pair_stats(img, shifted, "same_pose")
    assert s2.matched > 100 and s2.verified < 0.05 * s2.matched  # matched, but 12 px away: not verified
    dark = cv2.convertScaleAbs(img, alpha=0.25)  # a monotone brightness change keeps ORB descriptors
    assert pair_stats(dark, img, "same_pose").success > 0.6


def test_epipolar_verification_keeps_a_rigid_motion_and_drops_outliers():
    img = _texture(1, (300, 400))
    H = np.array([[1.0, 0.01, 6.0], [-0.01, 1.0, 3.0], [0.0, 0.0, 1.0]])
    moved = cv2.warpPerspective(img, H, (400, 300))
    s = pair_stats(img, moved, "epipolar")
    assert s.verified > 0.6 * s.extracted
    other = _texture(7, (300, 400))
    s_bad = pair_stats(img, other, "epipolar")
    assert s_bad.success < 0.1


def test_matching_is_mutual_and_deterministic():
    img = _texture(2)
    fa, fb = detect(img), detect(np.roll(img, 3, axis=0))
    p1, p2 = match(fa, fb), match(fa, fb)
    assert np.array_equal(p1, p2) and len(p1) > 50
    assert len(np.unique(p1[:, 1])) == len(p1)  # mutual: no feature used twice
    assert detect(np.zeros((50, 50), np.uint8), FeatureConfig()).xy.shape == (0, 2)


def test_lk_tracking_of_consecutive_frames():
    from lvio.enhance.features import track

    img = _texture(3, (300, 400))
    moved = np.roll(img, (2, 3), axis=(0, 1))
    s = track(img, moved)
    assert s.extracted > 200 and s.success > 0.9
    noise = np.random.default_rng(5).integers(0, 256, (300, 400)).astype(np.uint8)
    assert track(img, noise).success < 0.2
    assert track(np.zeros((60, 80), np.uint8), np.zeros((60, 80), np.uint8)).extracted == 0


def test_noise_floor_rejects_pure_noise_and_keeps_real_corners():
    from lvio.enhance.features import corners, local_noise, noise_eigen_quantile

    rng = np.random.default_rng(6)
    cfg, plain = FeatureConfig(), FeatureConfig(noise_k=None)
    noise = np.clip(np.round(60 + rng.normal(0, 8, (240, 320))), 0, 255).astype(np.uint8)
    assert local_noise(noise).mean() == pytest.approx(8.0, rel=0.15)
    assert len(corners(noise, plain)) > 300  # the relative quality threshold lets noise fill the budget
    assert len(corners(noise, cfg)) <= 3  # the noise floor does not
    # a checkerboard (true corners every 20 px) under the same noise: the floor keeps the corners
    yy, xx = np.mgrid[0:240, 0:320]
    board = np.where(((yy // 20) + (xx // 20)) % 2 == 0, 40, 90).astype(np.float32)
    noisy = np.clip(np.round(board + rng.normal(0, 8, board.shape)), 0, 255).astype(np.uint8)
    pts = corners(noisy, cfg).reshape(-1, 2)
    on_corner = np.hypot(*(((pts + 0.5) % 20.0 + 10.0) % 20.0 - 10.0).T) <= 3.0  # within 3 px of a grid node
    assert len(pts) >= 100 and on_corner.mean() >= 0.9
    assert on_corner.mean() > 1.5 * np.mean(np.hypot(*(((corners(noisy, plain).reshape(-1, 2) + 0.5) % 20.0
                                                         + 10.0) % 20.0 - 10.0).T) <= 3.0)
    # the calibration is s^2-scaled: ~0.1 % of pure-noise pixels exceed it at noise_k = 1
    z = rng.normal(0, 5.0, (400, 400)).astype(np.float32)
    frac = (cv2.cornerMinEigenVal(z, 3, ksize=3)[8:-8, 8:-8] > 25.0 * noise_eigen_quantile(3)).mean()
    assert 0.0003 < frac < 0.003


def test_sequence_results_do_not_depend_on_threads_or_repetition():
    from lvio.enhance.evaluate import evaluate_sequence
    from lvio.enhance.synth import darken

    base = _texture(4, (180, 320))
    frames = [darken(np.roll(base, (k, 2 * k), axis=(0, 1)), gain=0.05, seed=k) for k in range(5)]
    key = lambda res: {m: (r.extracted, r.matched, r.verified) for m, r in res.items()}  # noqa: E731
    n = cv2.getNumThreads()
    try:
        first = key(evaluate_sequence(frames, ["raw", "default"]))
        cv2.setNumThreads(1)
        single = key(evaluate_sequence(frames, ["raw", "default"]))
    finally:
        cv2.setNumThreads(n)
    assert first == single == key(evaluate_sequence(frames, ["raw", "default"]))
    assert first["default"][0] > 0


def test_noise_floor_holds_for_spatially_correlated_noise():
    """Bayer-mosaic noise, demosaiced (as a colour camera's): the Immerkaer sigma sees only its
    high-pass part, so the white-noise floor lets the noise fill the corner budget; the floor with
    the measured correlation factor rejects it and keeps a checkerboard's corners."""
    from lvio.enhance.features import (
        _tile_noise,
        corners,
        local_noise,
        noise_correlation,
        noise_eigen_quantile,
    )

    rng = np.random.default_rng(7)

    def bayer(base):  # noise once per photosite, then bilinear demosaicing, then Rec. 601 gray
        m = np.clip(np.round(base + rng.normal(0, 8, base.shape)), 0, 255).astype(np.uint8)
        return cv2.cvtColor(cv2.cvtColor(m, cv2.COLOR_BayerBG2BGR), cv2.COLOR_BGR2GRAY)

    def white_floor(gray, k=2.5):  # the floor without the correlation factor
        s = local_noise(gray)
        return (cv2.cornerMinEigenVal(gray.astype(np.float32), 3, ksize=3) > k * s * s * noise_eigen_quantile(3))

    def on_node(pts):
        return np.hypot(*(((pts.reshape(-1, 2) + 0.5) % 20.0 + 10.0) % 20.0 - 10.0).T) <= 3.0

    cfg = FeatureConfig()
    noise = bayer(np.full((240, 320), 60.0))
    sig, floor, t = _tile_noise(noise, cfg.noise_tile)
    assert noise_correlation(cv2.cornerMinEigenVal(noise.astype(np.float32), 3, ksize=3), sig, floor, t, 3) > 5.0
    assert white_floor(noise).mean() > 0.05  # the white-noise floor: >5 % of pure-noise pixels pass
    assert len(cv2.goodFeaturesToTrack(noise, 500, 0.01, 8, blockSize=3,
                                       mask=white_floor(noise).astype(np.uint8))) == 500
    assert len(corners(noise, cfg)) <= 3
    yy, xx = np.mgrid[0:240, 0:320]
    board = bayer(np.where(((yy // 20) + (xx // 20)) % 2 == 0, 40, 110).astype(np.float32))
    pts = corners(board, cfg)
    assert len(pts) >= 120 and on_node(pts).mean() >= 0.9  # 11 x 15 interior nodes
    white = cv2.goodFeaturesToTrack(board, 500, 0.01, 8, blockSize=3, mask=white_floor(board).astype(np.uint8))
    assert on_node(white).mean() < 0.6  # the white-noise floor mixes in noise corners
    # a smooth random texture without sensor noise looks like strongly correlated noise: capped
    tex = _texture()
    sig, floor, t = _tile_noise(tex, cfg.noise_tile)
    c = noise_correlation(cv2.cornerMinEigenVal(tex.astype(np.float32), 3, ksize=3), sig, floor, t, 3)
    assert c == cfg.noise_corr_max and len(corners(tex, cfg)) > 200


def test_default_lk_window_tracks_correlated_noise_better_than_vins_21():
    """Spatially correlated (blurred) noise makes a 21x21 LK window wander; the default 41x41 window
    averages it out (same corners, same 1 px forward-backward and RANSAC checks)."""
    from lvio.enhance.features import track

    rng = np.random.default_rng(5)
    tex = cv2.normalize(cv2.GaussianBlur(rng.standard_normal((300, 400)).astype(np.float32), (0, 0), 3.0),
                        None, 40, 215, cv2.NORM_MINMAX)

    def frame(dx: float, seed: int) -> np.ndarray:
        t = cv2.warpAffine(tex, np.float32([[1, 0, dx], [0, 1, 1.7]]), (400, 300), flags=cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REFLECT)
        noise = cv2.GaussianBlur(np.random.default_rng(seed).standard_normal(t.shape).astype(np.float32), (0, 0), 1.0)
        return np.clip(t + 45.0 * noise, 0, 255).astype(np.uint8)

    pairs = [(frame(0.0, 2 * k), frame(2.3 + 0.4 * k, 2 * k + 1)) for k in range(4)]

    def success(cfg: FeatureConfig) -> float:
        stats = [track(a, b, cfg) for a, b in pairs]
        return sum(s.verified for s in stats) / sum(s.extracted for s in stats)

    assert FeatureConfig().lk_window == 41
    s21, s41 = success(FeatureConfig(lk_window=21)), success(FeatureConfig())
    assert s41 > 0.95 and s41 > s21 + 0.08, (s21, s41)
