"""Typed records that flow between lvio's stages.

Conventions (one clock, one frame rule):
- Times are float seconds in the log's clock (``float`` for scalars, ``float64`` arrays).
- A transform named ``T_a_b`` maps points from frame ``b`` into frame ``a``: ``p_a = T_a_b @ p_b``.
- IMU vectors are in the IMU frame, which is lvio's body frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

SensorKind = Literal["imu", "lidar", "camera"]


@dataclass(frozen=True)
class ImuBatch:
    """N IMU samples, time-ordered.

    t: (N,) float64 seconds; gyro: (N, 3) rad/s; accel: (N, 3) m/s^2 specific force (a static,
    level IMU reads about +9.81 on its up axis).
    """

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    topic: str = "imu"

    def __post_init__(self) -> None:
        n = len(self.t)
        if self.gyro.shape != (n, 3) or self.accel.shape != (n, 3):
            raise ValueError(
                f"ImuBatch shapes disagree: t {self.t.shape}, gyro {self.gyro.shape}, accel {self.accel.shape}"
            )

    def __len__(self) -> int:
        return len(self.t)

    @property
    def stamp(self) -> float:
        """Time of the first sample (used to order the merged stream)."""
        return float(self.t[0]) if len(self.t) else float("nan")

    def slice_time(self, t0: float, t1: float) -> ImuBatch:
        """Samples with t0 <= t <= t1."""
        i0 = int(np.searchsorted(self.t, t0, side="left"))
        i1 = int(np.searchsorted(self.t, t1, side="right"))
        return ImuBatch(self.t[i0:i1], self.gyro[i0:i1], self.accel[i0:i1], self.topic)

    @staticmethod
    def concat(batches: list[ImuBatch]) -> ImuBatch:
        if not batches:
            return ImuBatch(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)))
        return ImuBatch(
            np.concatenate([b.t for b in batches]),
            np.concatenate([b.gyro for b in batches]),
            np.concatenate([b.accel for b in batches]),
            batches[0].topic,
        )


@dataclass(frozen=True)
class LidarScan:
    """One LiDAR sweep in the LiDAR frame.

    stamp: sweep start time (s). xyz: (N, 3) float32 metres. intensity: (N,) float32.
    ring: (N,) int16 laser index (0 = lowest beam) or None when the sensor has no rings.
    t_offset: (N,) float32 seconds since ``stamp`` for each point, or None when the log has no
    per-point time (deskew is then skipped and reported in health data).
    """

    stamp: float
    xyz: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray | None = None
    t_offset: np.ndarray | None = None
    topic: str = "lidar"
    frame_id: str = ""
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.xyz)

    @property
    def duration(self) -> float:
        """Time between the first and last point (0 without per-point times)."""
        if self.t_offset is None or len(self.t_offset) == 0:
            return 0.0
        return float(self.t_offset.max() - self.t_offset.min())


@dataclass(frozen=True)
class Image:
    """One camera frame. ``array`` is HxW (mono) or HxWx3 (``encoding`` says the channel order).

    ``reduction``: the sensor image was decoded at 1/reduction of its size (1, 2, 4, 8): pixel
    (u, v) here is (s (u + 0.5) - 0.5, s (v + 0.5) - 0.5) in the full image; use
    ``CameraModel.scaled(reduction)`` for its intrinsics.
    """

    stamp: float
    array: np.ndarray
    encoding: str
    topic: str = "camera"
    frame_id: str = ""
    reduction: int = 1

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return int(self.array.shape[1]), int(self.array.shape[0])


Measurement = ImuBatch | LidarScan | Image


def measurement_kind(m: Measurement) -> SensorKind:
    if isinstance(m, ImuBatch):
        return "imu"
    if isinstance(m, LidarScan):
        return "lidar"
    if isinstance(m, Image):
        return "camera"
    raise TypeError(f"not a measurement: {type(m).__name__}")
