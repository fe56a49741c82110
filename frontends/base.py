"""Shared front-end interface: what any front end (LiDAR, visual, IMU) hands the back end.

Conventions (see lvio.calibration): ``T_a_b`` maps points from frame b into frame a; the body frame is
the IMU frame. Information matrices follow gtsam's Pose3 tangent order ``[omega, v]`` (rotation first),
right perturbation ``T * Exp(xi)``, expressed in the body frame; degenerate directions carry ~0 information.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

PoseAtFn = Callable[[np.ndarray], np.ndarray]
"""times (N,) [s] -> (N, 4, 4) predicted ``T_world_imu`` (IMU propagation with the latest bias)."""


@dataclass
class PoseProposal:
    """One front end's absolute pose estimate of the body at time ``t``.

    Attributes:
        source: "lidar" | "visual" | "imu".
        t: time of the pose [s].
        T_world_imu: 4x4 absolute pose of the body (IMU) frame in the world frame at ``t``.
        information: 6x6 information, order [rot, trans], body frame; degenerate directions ~0.
        ok: the front end trusts the estimate.
        health: the stage's health dataclass (``dataclasses.asdict``-able).
    """

    source: str
    t: float
    T_world_imu: np.ndarray
    information: np.ndarray
    ok: bool
    health: Any = None

    def __post_init__(self) -> None:
        self.T_world_imu = np.asarray(self.T_world_imu, dtype=float)
        self.information = np.asarray(self.information, dtype=float)
        if self.T_world_imu.shape != (4, 4):
            raise ValueError(f"PoseProposal.T_world_imu must be 4x4, got {self.T_world_imu.shape}")
        if self.information.shape != (6, 6):
            raise ValueError(f"PoseProposal.information must be 6x6, got {self.information.shape}")
