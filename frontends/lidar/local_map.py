"""Local feature map: edge and plane points of the most recent keyframes in the world frame,
voxel down-sampled, with one scipy cKDTree per class (rebuilt when a keyframe enters).

Optionally (``fit=MapFitParams``) every map point also gets the plane / line fitted to its k nearest
map neighbours when a keyframe enters (LOAM's acceptance tests), so that scan-to-map association
needs one 1-NN query per feature instead of a k-NN query plus a fit (:mod:`matching`, ``"map"``).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from lvio.frontends.lidar.pca import line_fits, plane_fits, rigid
from lvio.frontends.lidar.voxel import voxel_downsample
from scipy.spatial import cKDTree


@dataclass
class MapStats:
    keyframes: int = 0
    edge_points: int = 0
    plane_points: int = 0


@dataclass
class MapFitParams:
    """k neighbours within ``max_dist`` (m); plane: all within ``plane_max_dist`` (m); line:
    largest eigenvalue > ``edge_eig_ratio`` x the second."""

    k: int = 5
    max_dist: float = 1.0
    plane_max_dist: float = 0.2
    edge_eig_ratio: float = 10.0


@dataclass
class MapFits:
    """Per map point: plane (n, d, ok) of the plane points, line (u, x0, ok) of the edge points."""

    plane_n: np.ndarray
    plane_d: np.ndarray
    plane_ok: np.ndarray
    line_u: np.ndarray
    line_x0: np.ndarray
    line_ok: np.ndarray


def _fit_all(tree: cKDTree | None, pts: np.ndarray, p: MapFitParams, kind: str):
    m = len(pts)
    a, b, ok = np.zeros((m, 3)), np.zeros((m, 3) if kind == "line" else m), np.zeros(m, dtype=bool)
    if tree is None or m < p.k:
        return a, b, ok
    dist, nn = tree.query(pts, k=p.k, distance_upper_bound=p.max_dist)
    full = np.isfinite(dist[:, -1])
    nb = pts[nn[full]]
    if kind == "plane":
        n, d, good = plane_fits(nb, p.plane_max_dist)
    else:
        n, d, good = line_fits(nb, p.edge_eig_ratio)
    a[full], b[full], ok[full] = n, d, good
    return a, b, ok


class LocalMap:
    """Sliding window of ``max_keyframes`` keyframes; ``edges`` / ``planes`` are (M, 3) world points."""

    def __init__(self, max_keyframes: int = 20, edge_voxel: float = 0.2, plane_voxel: float = 0.4,
                 voxel_mode: str = "centroid", fit: MapFitParams | None = None):
        self.max_keyframes = max_keyframes
        self.voxel_mode = voxel_mode
        self.edge_voxel, self.plane_voxel = edge_voxel, plane_voxel
        self.fit_params = fit
        self._frames: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max_keyframes)
        self.clear()

    @property
    def empty(self) -> bool:
        return len(self._frames) == 0

    def add(self, edges_body: np.ndarray, planes_body: np.ndarray, T_world_body: np.ndarray) -> None:
        """Insert one keyframe's features (body frame) at pose ``T_world_body``; rebuild trees (and fits)."""
        self._frames.append((rigid(T_world_body, edges_body), rigid(T_world_body, planes_body)))
        self.edges = voxel_downsample(np.concatenate([f[0] for f in self._frames]), self.edge_voxel, self.voxel_mode)
        self.planes = voxel_downsample(np.concatenate([f[1] for f in self._frames]), self.plane_voxel, self.voxel_mode)
        self.edge_tree = cKDTree(self.edges) if len(self.edges) else None
        self.plane_tree = cKDTree(self.planes) if len(self.planes) else None
        if self.fit_params is not None:
            pn, pd, pok = _fit_all(self.plane_tree, self.planes, self.fit_params, "plane")
            lu, lx, lok = _fit_all(self.edge_tree, self.edges, self.fit_params, "line")
            self.fits = MapFits(pn, pd, pok, lu, lx, lok)

    def clear(self) -> None:
        self._frames.clear()
        self.edges, self.planes = np.zeros((0, 3)), np.zeros((0, 3))
        self.edge_tree = self.plane_tree = None
        self.fits: MapFits | None = None

    @property
    def stats(self) -> MapStats:
        return MapStats(len(self._frames), len(self.edges), len(self.planes))
