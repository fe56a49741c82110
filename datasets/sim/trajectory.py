"""Analytic C2 body motion along the roadway: T_world_imu(t), velocity, acceleration.

Chainage over time ``s(t)`` is a sum of quintic-smoothstep speed ramps (speed C2, so acceleration
is C1): v(t) = sum_i dv_i S((t - t_i)/T), s(t) = s_0 + sum_i dv_i T I((t - t_i)/T) with
I(u) = u^6 - 3u^5 + 2.5u^4 on [0, 1] and u - 1/2 beyond. The path P(s) (centreline + lateral
offset and wander + IMU height) is a quintic interpolating B-spline of dense samples, so
p(t) = P(s(t)) and v(t) = P'(s) s'(t) are exact derivatives of one model. Orientation: yaw along
the path tangent, pitch from the slope, plus floor vibration (roll/pitch sines at 3-9 Hz, scaled
by speed so it vanishes at rest).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lvio.datasets.sim.presets import Piece, TrajectoryConfig
from lvio.datasets.sim.roadway import Centreline, smoothstep
from scipy.interpolate import make_interp_spline

from lvio.errors import ConfigError


def _ramp_integral(u: np.ndarray) -> np.ndarray:
    """Integral of the quintic smoothstep from 0 to u (u^6 - 3u^5 + 2.5u^4 on [0,1], u - 1/2 after)."""
    uc = np.clip(u, 0.0, 1.0)
    inside = uc**4 * (uc * (uc - 3.0) + 2.5)
    return np.where(u <= 0, 0.0, np.where(u >= 1, u - 0.5, inside))


def _ramp_rate(u: np.ndarray) -> np.ndarray:
    """Derivative of the smoothstep: 30 u^2 (1 - u)^2 on [0, 1]."""
    uc = np.clip(u, 0.0, 1.0)
    return 30.0 * uc * uc * (1.0 - uc) ** 2


def euler_zyx(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), (N, 3, 3) (vectorised; scipy's from_euler is 20x slower)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    R = np.empty((len(yaw), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = -sp, cp * sr, cp * cr
    return R


@dataclass
class SpeedProfile:
    """v(t) = sum dv_i S((t - t_i)/T); ``stops`` lists (t_begin, t_end) of every standstill."""

    t_ramp: np.ndarray
    dv: np.ndarray
    T: float
    s0: float
    duration: float
    stops: list[tuple[float, float]]

    def s(self, t: np.ndarray) -> np.ndarray:
        u = (np.asarray(t)[..., None] - self.t_ramp) / self.T
        return self.s0 + (_ramp_integral(u) * self.dv * self.T).sum(-1)

    def v(self, t: np.ndarray) -> np.ndarray:
        u = (np.asarray(t)[..., None] - self.t_ramp) / self.T
        return (smoothstep(u) * self.dv).sum(-1)

    def a(self, t: np.ndarray) -> np.ndarray:
        u = (np.asarray(t)[..., None] - self.t_ramp) / self.T
        return (_ramp_rate(u) * self.dv).sum(-1) / self.T


def plan_speed(cfg: TrajectoryConfig, pieces: list[Piece], edges: np.ndarray) -> SpeedProfile:
    """Schedule the ramps: start, per-piece speed changes, stops mid-piece, stop at the end."""
    T = cfg.ramp_time
    s_start, s_end = cfg.start_margin, float(edges[-1]) - cfg.start_margin
    if s_end - s_start < 4 * cfg.speed * T:
        raise ConfigError("roadway too short for the trajectory", "roadway.pieces", "add length or reduce speed")
    events: list[tuple[float, float, float]] = []  # (s where the ramp starts, new speed, dwell after)
    speeds = [p.speed or cfg.speed for p in pieces]
    for i, p in enumerate(pieces):
        a, b = edges[i], edges[i + 1]
        if i > 0 and speeds[i] != speeds[i - 1] and s_start < a < s_end:
            events.append((a - 0.5 * (speeds[i - 1] + speeds[i]) * T / 2, speeds[i], 0.0))
        if p.stop_s > 0:
            mid = 0.5 * (a + b)
            if s_start < mid < s_end:
                events.append((mid - speeds[i] * T / 2, 0.0, p.stop_s))
                events.append((mid, speeds[i], 0.0))
    t, s, v = cfg.static_start, s_start, 0.0
    first = speeds[int(np.clip(np.searchsorted(edges, s_start, side="right") - 1, 0, len(pieces) - 1))]
    t_ramp, dv, stops = [t], [first], [(0.0, t)]
    s += first * T / 2
    t += T
    v = first
    events.sort(key=lambda e: e[0])
    events.append((s_end - v * T / 2, 0.0, cfg.static_end))
    for s_ev, v_new, dwell in events:
        if v == 0.0:  # resuming after a stop: start right away
            s_ev = s
        if s_ev < s - 1e-9:
            raise ConfigError(f"speed events too close together at chainage {s_ev:.1f} m", "roadway.pieces",
                              "space stops/speed changes further apart or shorten trajectory.ramp_time")
        t += (s_ev - s) / v if v > 0 else 0.0
        t_ramp.append(t)
        dv.append(v_new - v)
        s = s_ev + 0.5 * (v + v_new) * T
        t += T
        v = v_new
        if v == 0.0:
            stops.append((t, t + dwell))
            t += dwell
    if v != 0.0:
        raise ConfigError("trajectory does not end at rest", "trajectory")
    # Fix the final dv so the ramps sum to zero exactly (float drift).
    dv[-1] -= sum(dv)
    return SpeedProfile(np.array(t_ramp), np.array(dv), T, s_start, t, stops)


@dataclass
class BodyTrajectory:
    """T_world_imu(t) of the robot's IMU (the body frame: x forward, y left, z up)."""

    speed: SpeedProfile
    path: object  # BSpline P(s) -> (3,)
    dpath: object  # P'(s)
    cfg: TrajectoryConfig
    vib_freq: np.ndarray  # (3, n) Hz for roll, pitch, z
    vib_phase: np.ndarray  # (3, n)
    v_ref: float

    @property
    def duration(self) -> float:
        return self.speed.duration

    def _vib(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(amplitude-weighted sine sums (3, N), their time derivatives (3, N)) at full speed."""
        w = 2 * np.pi * self.vib_freq[..., None]
        ph = w * t[None, None, :] + self.vib_phase[..., None]
        amp = np.array([np.radians(self.cfg.vibration_deg), np.radians(self.cfg.vibration_deg), self.cfg.bounce])
        n = self.vib_freq.shape[1]
        val = amp[:, None] * np.sin(ph).sum(1) / n
        der = amp[:, None] * (w * np.cos(ph)).sum(1) / n
        return val, der

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_imu (N, 3, 3), p_world_imu (N, 3)) at times t (s)."""
        t = np.atleast_1d(np.asarray(t, float))
        s = self.speed.s(t)
        r = self.speed.v(t) / self.v_ref
        p = self.path(s)
        d = self.dpath(s)
        vib, _ = self._vib(t)
        p = p + np.stack([np.zeros_like(t), np.zeros_like(t), r * vib[2]], -1)
        yaw = np.arctan2(d[:, 1], d[:, 0])
        pitch = -np.arctan2(d[:, 2], np.hypot(d[:, 0], d[:, 1]))
        return euler_zyx(yaw, pitch + r * vib[1], r * vib[0]), p

    def velocity(self, t: np.ndarray) -> np.ndarray:
        """Exact world-frame velocity dp/dt (N, 3)."""
        t = np.atleast_1d(np.asarray(t, float))
        s, sd, sdd = self.speed.s(t), self.speed.v(t), self.speed.a(t)
        vib, dvib = self._vib(t)
        vz = (sdd / self.v_ref) * vib[2] + (sd / self.v_ref) * dvib[2]
        return self.dpath(s) * sd[:, None] + np.stack([np.zeros_like(t), np.zeros_like(t), vz], -1)

    def matrices(self, t: np.ndarray) -> np.ndarray:
        R, p = self.pose(t)
        T = np.tile(np.eye(4), (len(p), 1, 1))
        T[:, :3, :3], T[:, :3, 3] = R, p
        return T


def build_trajectory(cfg: TrajectoryConfig, cl: Centreline, pieces: list[Piece], edges: np.ndarray,
                     seed: int = 0) -> BodyTrajectory:
    rng = np.random.default_rng([seed, 11])
    speed = plan_speed(cfg, pieces, edges)
    s = np.arange(0.0, cl.length + 1e-9, 0.1)
    xyz, _, lat, up = cl.at(s)
    ph = rng.uniform(0, 2 * np.pi, 2)
    wander = cfg.wander * (0.6 * np.sin(2 * np.pi * s / 23.0 + ph[0]) + 0.4 * np.sin(2 * np.pi * s / 57.0 + ph[1]))
    P = xyz + (cfg.lateral_offset + wander)[:, None] * lat + cfg.imu_height * up
    spl = make_interp_spline(s, P, k=5)
    freq = np.array([[3.1, 5.3, 8.7], [2.7, 4.9, 7.9], [4.3, 6.1, 9.1]]) * rng.uniform(0.9, 1.1, (3, 3))
    phase = rng.uniform(0, 2 * np.pi, (3, 3))
    v_ref = max(max(p.speed for p in pieces), cfg.speed)
    return BodyTrajectory(speed, spl, spl.derivative(1), cfg, freq, phase, v_ref)
