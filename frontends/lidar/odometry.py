"""LiDAR-only odometry (no IMU): constant-velocity prediction + the LiDAR front end's scan-to-map match.

Per scan, like KISS-ICP's ``register_frame``:

    predict (constant twist from the last two poses) -> deskew with that motion -> features ->
    match against the local map -> keyframe when moved enough -> update the velocity.

The constant-velocity model ``T(t) = T_k Exp(xi (t - t_k))``, ``xi = Log(T_{k-1}^-1 T_k) / (t_k - t_{k-1})``
(body-frame twist, gtsam tangent order [omega, v]) also serves as the deskew ``pose_at``.
Without an IMU nothing observes the along-track motion in a smooth roadway: the degenerate direction
is held at this prediction, and on sim:roadway's 100 m smooth stretch LiDAR-only odometry (like
kiss-icp) still loses tens of metres along the track (see the report); that stretch needs the IMU.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from lvio.datasets.trajectory import Trajectory
from lvio.frontends.lidar.config import LidarConfig
from lvio.frontends.lidar.frontend import LidarFrontend, LidarResult

from lvio.calibration import invert_T
from lvio.records import LidarScan


@dataclass
class OdometryStep:
    """One processed scan: pose of the body at ``t`` (= the scan's end time), whether it became a
    keyframe, and the front end's result (health inside)."""

    t: float
    T_world_imu: np.ndarray
    keyframe: bool
    result: LidarResult


class LidarOnlyOdometry:
    """Scan-to-local-map LiDAR odometry with a constant-velocity model; poses are of the body (IMU) frame."""

    def __init__(self, cfg: LidarConfig | None = None, T_imu_lidar: np.ndarray | None = None,
                 T_world_start: np.ndarray | None = None):
        self.cfg = cfg or LidarConfig()
        self.frontend = LidarFrontend(self.cfg, T_imu_lidar)
        self._T0 = np.eye(4) if T_world_start is None else np.asarray(T_world_start, float)
        self.times: list[float] = []
        self.poses: list[np.ndarray] = []
        self._xi = np.zeros(6)                       # body twist per second [omega, v]
        self._T_kf: np.ndarray | None = None

    def pose_at(self, t: np.ndarray) -> np.ndarray:
        """Constant-velocity prediction from the last pose (identity motion before two poses exist)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if not self.poses:
            return np.repeat(self._T0[None], len(t), 0)
        T_k, t_k = gtsam.Pose3(self.poses[-1]), self.times[-1]
        return np.stack([T_k.compose(gtsam.Pose3.Expmap(self._xi * (ti - t_k))).matrix() for ti in t])

    def _is_keyframe(self, T: np.ndarray) -> bool:
        if self._T_kf is None:
            return True
        d = invert_T(self._T_kf) @ T
        ang = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
        return bool(np.linalg.norm(d[:3, 3]) >= self.cfg.keyframe_translation or ang >= self.cfg.keyframe_rotation_deg)

    def process(self, scan: LidarScan) -> OdometryStep:
        """Register one scan; returns its pose at the scan end time."""
        res = self.frontend.process(scan, self.pose_at)
        T = res.proposal.T_world_imu                  # the match, or the prediction when not ok
        t = res.proposal.t
        if self.poses and t > self.times[-1]:
            self._xi = gtsam.Pose3.Logmap(gtsam.Pose3(invert_T(self.poses[-1]) @ T)) / (t - self.times[-1])
        if res.health.status == "empty scan" and self.poses:
            T = self.pose_at(np.array([t]))[0]
        kf = res.health.status in ("ok", "no map") and self._is_keyframe(T)
        if kf:
            self.frontend.add_keyframe(res, T)
            self._T_kf = T
        self.times.append(t)
        self.poses.append(T)
        return OdometryStep(t, T, kf, res)

    def run(self, scans) -> Trajectory:
        """Process an iterable of scans; returns the body trajectory (one pose per scan)."""
        for s in scans:
            self.process(s)
        return self.trajectory

    @property
    def trajectory(self) -> Trajectory:
        if not self.poses:
            return Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)), name="lvio-lidar", frame="imu")
        return Trajectory.from_matrices(np.array(self.times), np.stack(self.poses), name="lvio-lidar", frame="imu")
