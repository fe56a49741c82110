"""Motion compensation (deskew) of one sweep with full SE(3) per point.

Every point i, measured at ``t_i = stamp + t_offset[i]`` in the LiDAR frame, is mapped into the body
(IMU) frame at the sweep end ``t_end``:

    p_imu_end = T_world_imu(t_end)^-1  T_world_imu(t_i)  T_imu_lidar  p_lidar          (1)

``T_world_imu(t)`` is asked from the predictor at ``samples`` knots spanning the sweep, interpolated
(rotation by slerp, translation linearly: full SE(3) as in FAST-LIO, not rotation only) onto a fine
time grid of ``resolution`` seconds, and each point takes the pose of its grid cell (the error is
below ``resolution/2 * |omega| * range``: 0.7 mm at 0.5 ms, 0.56 rad/s, 5 m).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from lvio.calibration import invert_T


def interpolate_poses(t_knots: np.ndarray, T_knots: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses at times ``t`` from K knot poses (K, 4, 4): slerp + linear translation, clamped."""
    out = np.tile(np.eye(4), (len(t), 1, 1))
    if len(t_knots) == 1:
        out[:] = T_knots[0]
        return out
    tc = np.clip(t, t_knots[0], t_knots[-1])
    out[:, :3, :3] = Slerp(t_knots, Rotation.from_matrix(T_knots[:, :3, :3]))(tc).as_matrix()
    for d in range(3):
        out[:, d, 3] = np.interp(tc, t_knots, T_knots[:, d, 3])
    return out


def deskew_to_end(xyz_lidar: np.ndarray, t_offset: np.ndarray, stamp: float, pose_at,
                  T_imu_lidar: np.ndarray, samples: int = 24,
                  resolution: float = 5e-4) -> tuple[np.ndarray, float, np.ndarray]:
    """Apply equation (1). Returns (points in the IMU frame at t_end (N, 3) float64, t_end, T_world_imu(t_end)).

    ``pose_at``: times (M,) -> (M, 4, 4) predicted ``T_world_imu``; called once with ``samples`` knots."""
    t_off = np.asarray(t_offset, dtype=np.float64)
    t_lo, t_hi = float(t_off.min()), float(t_off.max())
    t_end = stamp + t_hi
    knots = stamp + np.linspace(t_lo, t_hi, max(2, samples)) if t_hi > t_lo else np.array([t_end])
    T_knots = np.asarray(pose_at(knots), dtype=np.float64)
    if T_knots.shape != (len(knots), 4, 4):
        raise ValueError(f"pose_at returned shape {T_knots.shape}, expected {(len(knots), 4, 4)}")
    if not np.isfinite(T_knots).all():
        raise ValueError("pose_at returned non-finite poses")
    T_end = T_knots[-1]
    # Relative to the end pose, with the extrinsic folded in: T_imuend_lidar(t) = T_end^-1 T(t) T_imu_lidar.
    T_rel = invert_T(T_end)[None] @ T_knots
    n_bins = max(1, int(np.ceil((t_hi - t_lo) / resolution)) + 1)
    grid = stamp + t_lo + np.arange(n_bins) * resolution
    T_grid = interpolate_poses(knots, T_rel, grid) @ T_imu_lidar
    b = np.clip(np.rint((t_off - t_lo) / resolution).astype(np.int64), 0, n_bins - 1)
    # Points grouped by bin would save the gather; (N, 3, 4) gather + einsum is ~1 ms for 30k points.
    Tb = T_grid[b]
    x = xyz_lidar.astype(np.float64)
    out = np.einsum("nij,nj->ni", Tb[:, :3, :3], x) + Tb[:, :3, 3]
    return out, t_end, T_end
