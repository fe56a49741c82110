"""IMU samples from the analytic trajectory, with an Ellipse2-N-class noise model.

Sample k at t_k = k / rate reports the *interval average* over [t_k, t_k+1] that a strapdown IMU
delivers (delta-angle and delta-velocity divided by dt), expressed so that the piecewise-constant
integration gtsam's preintegration performs is exact on the sample grid:

    gyro_k  = Log(R_k^T R_k+1) / dt                       (so R_k+1 = R_k Exp(gyro_k dt))
    accel_k = R_k^T ((v_k+1 - v_k) / dt - g),  g = (0, 0, -9.81)   (specific force, f = R^T (a - g))

with R, v exact values of the analytic model. These differ from the instantaneous rate/force at
t_k by O(dt) (they equal them at the interval midpoint to O(dt^2)).

Noise (continuous-time densities, Kalibr units; defaults in presets.ImuConfig):
white noise sigma_d = density / sqrt(dt) per sample; bias random walk b_k+1 = b_k + rw sqrt(dt) n_k;
plus a constant turn-on bias drawn once per run (N(0, *_bias_sigma) per axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lvio.datasets.sim.presets import ImuConfig
from lvio.datasets.sim.trajectory import BodyTrajectory
from scipy.spatial.transform import Rotation


@dataclass
class ImuData:
    """All IMU samples of a run plus the truth needed to check them."""

    t: np.ndarray  # (N,) s
    gyro: np.ndarray  # (N, 3) rad/s
    accel: np.ndarray  # (N, 3) m/s^2
    gyro_true: np.ndarray  # (N, 3) noiseless
    accel_true: np.ndarray  # (N, 3) noiseless
    gyro_bias: np.ndarray  # (N, 3) true bias (turn-on + random walk) at each sample
    accel_bias: np.ndarray  # (N, 3)
    R: np.ndarray  # (N, 3, 3) R_world_imu at t
    p: np.ndarray  # (N, 3)
    v: np.ndarray  # (N, 3) world velocity


def simulate_imu(traj: BodyTrajectory, cfg: ImuConfig, gravity: float, seed: int) -> ImuData:
    dt = 1.0 / cfg.rate_hz
    n = int(np.floor(traj.duration * cfg.rate_hz + 1e-9)) + 1
    t = np.arange(n + 1) * dt
    R, p = traj.pose(t)
    v = traj.velocity(t)
    g = np.array([0.0, 0.0, -gravity])
    dR = np.einsum("nji,njk->nik", R[:-1], R[1:])
    gyro = Rotation.from_matrix(dR).as_rotvec() / dt
    acc_world = (v[1:] - v[:-1]) / dt - g
    accel = np.einsum("nji,nj->ni", R[:-1], acc_world)
    t, R, p, v = t[:-1], R[:-1], p[:-1], v[:-1]
    zeros = np.zeros((n, 3))
    if cfg.noiseless:
        return ImuData(t, gyro.copy(), accel.copy(), gyro, accel, zeros, zeros.copy(), R, p, v)
    rng = np.random.default_rng([seed, 3])
    bg0 = rng.normal(0.0, cfg.gyro_bias_sigma, 3)
    ba0 = rng.normal(0.0, cfg.accel_bias_sigma, 3)
    sq = np.sqrt(dt)
    bg = bg0 + np.vstack([zeros[:1], np.cumsum(rng.standard_normal((n - 1, 3)) * cfg.gyro_random_walk * sq, 0)])
    ba = ba0 + np.vstack([zeros[:1], np.cumsum(rng.standard_normal((n - 1, 3)) * cfg.accel_random_walk * sq, 0)])
    wg = rng.standard_normal((n, 3)) * cfg.gyro_noise_density / sq
    wa = rng.standard_normal((n, 3)) * cfg.accel_noise_density / sq
    return ImuData(t, gyro + bg + wg, accel + ba + wa, gyro, accel, bg, ba, R, p, v)
