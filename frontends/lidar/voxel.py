"""Voxel-grid down-sampling (centroid per occupied voxel, like PCL's VoxelGrid), numpy only."""

from __future__ import annotations

import numpy as np

_OFF = 1 << 20          # 21 bits per axis: +-1M voxels (e.g. +-200 km at 0.2 m)


def voxel_keys(points: np.ndarray, size: float) -> np.ndarray:
    """One int64 key per point for the voxel of edge ``size`` metres holding it."""
    k = np.floor(points * (1.0 / size)).astype(np.int64) + _OFF
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def voxel_downsample(points: np.ndarray, size: float, mode: str = "centroid") -> np.ndarray:
    """One point per occupied voxel (M, 3): the centroid (``mode="centroid"``, averages noise) or
    the point nearest the voxel centre (``"nearest"``, always a real surface sample, no smearing
    across corners). ``size <= 0`` or an empty cloud returns the input."""
    if size <= 0 or len(points) == 0:
        return points
    k = voxel_keys(points, size)
    if mode == "nearest":
        off = points * (1.0 / size)
        dc = ((off - np.floor(off) - 0.5) ** 2).sum(axis=1)
        o = np.lexsort((dc, k))
    else:
        o = np.argsort(k)
    ks = k[o]
    start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    if mode == "nearest":
        return points[o[start]]
    cnt = np.diff(np.r_[start, len(ks)])
    return np.add.reduceat(points[o], start, axis=0) / cnt[:, None]
