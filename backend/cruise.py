"""Cruise speed: the mean speed over the last seconds of well-observed odometry (seeds a velocity hold).

Where the LiDAR is degenerate along the roadway the back end holds the velocity along that direction
(:func:`lvio.backend.lidar_factor.velocity_hold_factor`), so the along-track drift across the whole
stretch is the speed error at the moment the hold begins, times the stretch's duration. The smoother's
*instantaneous* velocity there is a poor seed: where the LiDAR's along-track information fades out
(the last supports before a smooth stretch), small attitude errors leak gravity into the along-track
acceleration (0.02 deg of pitch = 3.4 mm/s^2) and the filtered speed wanders by +-10-25 mm/s (sim
roadway) while the positions stay within centimetres. The path length over the last ``window`` seconds,
fitted by least squares against time, measures the same cruise speed far better (1-2 mm/s from
centimetre positions over 10 s); :class:`CruiseSpeed` fits it and says when it may not be used
(too short a history, a speed change inside the window, positions already held).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass
class CruiseConfig:
    """Settings of the cruise-speed seed (units in comments)."""

    window: float = 10.0  # s of keyframe positions fitted
    min_span: float = 6.0  # s: shorter history -> no estimate
    min_points: int = 10  # keyframes in the window
    max_speed_change: float = 0.1  # m/s: smoother speeds in the window spread more -> not cruising
    sigma_floor: float = 0.003  # m/s: the seed is never more certain than this
    max_positions: int = 400  # history kept


@dataclass
class CruiseEstimate:
    speed: float  # m/s, mean path speed over the window
    sigma: float  # m/s, its standard error (>= sigma_floor)
    span: float  # s covered
    n: int  # keyframes used


class CruiseSpeed:
    """History of well-observed keyframe positions and the least-squares path speed over it."""

    def __init__(self, cfg: CruiseConfig | None = None):
        self.cfg = cfg or CruiseConfig()
        self._hist: deque = deque(maxlen=self.cfg.max_positions)  # (t, p (3,), speed)

    def add(self, t: float, p_world: np.ndarray, speed: float) -> None:
        """A keyframe whose position the LiDAR observed along every direction (no hold)."""
        self._hist.append((float(t), np.asarray(p_world, float).copy(), float(speed)))

    def reset(self) -> None:
        self._hist.clear()

    def estimate(self, t_now: float) -> tuple[CruiseEstimate | None, str]:
        """(estimate, "") or (None, why not): slope of the path length s(t) = sum |p_i - p_{i-1}|."""
        c = self.cfg
        rows = [r for r in self._hist if t_now - c.window <= r[0] <= t_now]
        if len(rows) < c.min_points:
            return None, f"{len(rows)} keyframes in the last {c.window:g} s"
        t = np.array([r[0] for r in rows])
        if t[-1] - t[0] < c.min_span:
            return None, f"history spans {t[-1] - t[0]:.1f} s < {c.min_span:g} s"
        sp = np.array([r[2] for r in rows])
        if sp.max() - sp.min() > c.max_speed_change:
            return None, f"speed changed by {sp.max() - sp.min():.2f} m/s in the window (not cruising)"
        p = np.stack([r[1] for r in rows])
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]
        A = np.column_stack([t - t.mean(), np.ones_like(t)])
        (slope, _), res, *_ = np.linalg.lstsq(A, s, rcond=None)
        dof = max(len(t) - 2, 1)
        resid_var = float(res[0]) / dof if len(res) else 0.0
        stderr = np.sqrt(resid_var / max(float(np.sum((t - t.mean()) ** 2)), 1e-12))
        return CruiseEstimate(float(slope), float(max(stderr, c.sigma_floor)), float(t[-1] - t[0]), len(t)), ""
