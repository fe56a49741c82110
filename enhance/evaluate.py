"""Benchmark every enhancement method on image pairs and on sequences (pure: arrays in, records out).

Pairs: a low-light image and its normal-light twin (same pose). Quality = PSNR / SSIM / Delta-E of
the enhanced low image against the (untouched) normal one (:mod:`lvio.enhance.metrics`); features =
points extracted in the enhanced low image, matched against the normal image, verified by the
3 px same-pose rule (:mod:`lvio.enhance.features`).
Sequences: every frame through the method (one :class:`Enhancer` per sequence, so the temporal
smoothing acts), corners tracked between consecutive frames (LK), verified by a RANSAC fundamental matrix.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from lvio.enhance.features import FeatureConfig, MatchStats, pair_stats, track
from lvio.enhance.metrics import quality
from lvio.enhance.pipeline import METHODS, EnhanceConfig, Enhancer


@dataclass
class MethodResult:
    """Totals for one method on one data set (pairs or a sequence)."""

    method: str
    n: int = 0  # pairs / frame pairs
    extracted: int = 0
    matched: int = 0
    verified: int = 0
    psnr_db: float | None = None  # mean over pairs (pairs only)
    ssim: float | None = None
    delta_e: float | None = None
    ms_per_frame: float = 0.0
    per_item: list[dict] = field(default_factory=list)

    @property
    def success(self) -> float:
        return self.verified / self.extracted if self.extracted else 0.0

    def add(self, s: MatchStats) -> None:
        self.n += 1
        self.extracted += s.extracted
        self.matched += s.matched
        self.verified += s.verified


def evaluate_pairs(pairs: list[tuple[str, np.ndarray, np.ndarray]], methods: list[str] | None = None,
                   cfg: EnhanceConfig | None = None, fcfg: FeatureConfig | None = None) -> dict[str, MethodResult]:
    """``pairs``: (name, low, high) 8-bit images. Returns method -> totals and per-pair scores."""
    out: dict[str, MethodResult] = {}
    for m in methods or list(METHODS):
        res = MethodResult(m)
        q, ms = [], []
        for name, low, high in pairs:
            enh = Enhancer(cfg, m)
            img = enh(low)
            ms.append(enh.stats.ms)
            s = pair_stats(img, high, "same_pose", fcfg)
            res.add(s)
            sc = quality(img, high)
            q.append((sc.psnr_db, sc.ssim, sc.delta_e))
            res.per_item.append({"name": name, "psnr_db": sc.psnr_db, "ssim": sc.ssim, "delta_e": sc.delta_e,
                                 "extracted": s.extracted, "verified": s.verified})
        if q:
            a = np.array(q)
            res.psnr_db, res.ssim, res.delta_e = (float(v) for v in a.mean(axis=0))
            res.ms_per_frame = float(np.median(ms))
        out[m] = res
    return out


def evaluate_sequence(frames: Iterable[np.ndarray], methods: list[str] | None = None,
                      cfg: EnhanceConfig | None = None, fcfg: FeatureConfig | None = None) -> dict[str, MethodResult]:
    """Consecutive-frame feature matching after each method (frames: 8-bit arrays, in order)."""
    frames = list(frames)
    out: dict[str, MethodResult] = {}
    for m in methods or list(METHODS):
        enh = Enhancer(cfg, m)
        res = MethodResult(m)
        prev, ms = None, []
        for f in frames:
            cur = enh(f)
            ms.append(enh.stats.ms)
            if prev is not None:
                res.add(track(prev, cur, fcfg))
            prev = cur
        res.ms_per_frame = float(np.median(ms)) if ms else 0.0
        out[m] = res
    return out
