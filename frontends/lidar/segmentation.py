"""Ground and cluster segmentation on the range image (LeGO-LOAM, Shan & Englot IROS 2018).

Ground: vertically adjacent cells in the lowest rows whose connecting segment is within
``ground_max_slope_deg`` of the mount plane. Clusters: 4-neighbour cells (azimuth wraps) join when
the angle criterion holds (Bogoslavskyi & Stachniss 2016):

    beta = atan2(d2 sin(alpha), d1 - d2 cos(alpha)) > theta      d1 >= d2, alpha = beam spacing  (2)

Connected components of that graph come from ``scipy.ndimage.label`` (no loop over points).
Clusters with < ``min_cluster_points`` points, unless they have >= ``min_cluster_points_rings`` points
spanning >= ``min_cluster_rings`` rings, are noise and dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lvio.frontends.lidar.range_image import RangeImage
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


@dataclass
class Segmentation:
    """ground / kept: (R, C) bool; label: (R, C) cluster id (-1 = none); counts for health."""

    ground: np.ndarray
    kept: np.ndarray
    label: np.ndarray
    n_clusters: int
    n_dropped_points: int


def ground_mask(img: RangeImage, xyz: np.ndarray, ground_rows: int, max_slope_deg: float,
                mount_deg: float = 0.0) -> np.ndarray:
    """(R, C) ground cells: slope between rows i and i+1 (i < ground_rows) near the mount angle."""
    R, C = img.shape
    g = np.zeros((R, C), dtype=bool)
    rows = min(ground_rows, R - 1)
    if rows <= 0:
        return g
    lo, hi = img.index[:rows], img.index[1:rows + 1]
    both = (lo >= 0) & (hi >= 0)
    i_lo, i_hi = np.where(both, lo, 0).ravel(), np.where(both, hi, 0).ravel()
    d = [(xyz[:, c].take(i_hi) - xyz[:, c].take(i_lo)).reshape(lo.shape) for c in range(3)]
    # slope = atan2(dz, |dxy|) within mount +- max  <=>  tan(mount - max) |dxy| <= dz <= tan(mount + max) |dxy|
    hxy = np.hypot(d[0], d[1])
    lo_t, hi_t = np.tan(np.radians(mount_deg - max_slope_deg)), np.tan(np.radians(mount_deg + max_slope_deg))
    flat = both & (d[2] >= lo_t * hxy) & (d[2] <= hi_t * hxy)
    g[:rows] |= flat
    g[1:rows + 1] |= flat
    return g


def _edges(r_a: np.ndarray, r_b: np.ndarray, alpha: np.ndarray | float, theta: float) -> np.ndarray:
    """Equation (2) between neighbouring ranges (inf = empty never connects), without the arctan:
    beta > theta  <=>  d1 - d2 cos(alpha) <= 0  or  d2 sin(alpha) > tan(theta) (d1 - d2 cos(alpha))."""
    d1, d2 = np.maximum(r_a, r_b), np.minimum(r_a, r_b)
    with np.errstate(invalid="ignore"):
        den = d1 - d2 * np.cos(alpha)
        return np.isfinite(d1) & ((den <= 0) | (d2 * np.sin(alpha) > np.tan(theta) * den))


def _components(node: np.ndarray, h: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Connected components of the grid graph (nodes, horizontal edges with wrap, vertical edges).

    The graph is drawn on a doubled grid (nodes at even cells, edges between them) and labelled by
    ``scipy.ndimage.label`` with 4-connectivity; edges across the azimuth wrap are merged after."""
    R, C = node.shape
    G = np.zeros((2 * R - 1, 2 * C), dtype=bool)
    G[::2, ::2] = node
    G[::2, 1::2] = h
    G[1::2, ::2] = v
    G[::2, -1] = False                                                 # the wrap edge is merged below
    lab2, n = ndimage.label(G)
    lab = lab2[::2, ::2]
    wrap = h[:, -1]
    if wrap.any():
        a, b = lab[wrap, -1], lab[wrap, 0]
        g = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(n + 1, n + 1))
        _, merged = connected_components(g, directed=False)
        lab = merged[lab]
    return lab


def segment(img: RangeImage, xyz: np.ndarray, cfg) -> Segmentation:
    """Ground + angle-criterion clusters; returns which cells survive (ground or a large cluster)."""
    R, C = img.shape
    ground = ground_mask(img, xyz, cfg.ground_rows, cfg.ground_max_slope_deg, cfg.sensor_mount_angle_deg)
    rng = np.where(img.valid & ~ground, img.range, np.inf)
    theta = np.radians(cfg.segment_angle_deg)
    alpha_h = 2 * np.pi / C
    elev = np.nan_to_num(img.elevation, nan=0.0)
    alpha_v = np.abs(np.diff(elev))
    alpha_v = np.where(alpha_v > 1e-4, alpha_v, np.radians(2.0))[:, None]
    h = _edges(rng, np.roll(rng, -1, axis=1), alpha_h, theta)         # (i, j) -- (i, j+1 mod C)
    v = _edges(rng[:-1], rng[1:], alpha_v, theta)                       # (i, j) -- (i+1, j)
    lab = _components(np.isfinite(rng), h, v)
    member = np.isfinite(rng)
    lab_m = lab[member]
    n_lab = int(lab.max()) + 1
    size = np.bincount(lab_m, minlength=n_lab)
    rows_of = np.broadcast_to(np.arange(R)[:, None], (R, C))[member]
    in_ring = np.zeros((n_lab, R), dtype=bool)
    in_ring[lab_m, rows_of] = True
    rings = in_ring.sum(axis=1)
    good = (size >= cfg.min_cluster_points) | (
        (size >= cfg.min_cluster_points_rings) & (rings >= cfg.min_cluster_rings))
    good &= size > 0
    keep_cell = np.zeros((R, C), dtype=bool)
    keep_cell[member] = good[lab_m]
    new_id = np.cumsum(good) - 1
    label = np.full((R, C), -1, dtype=np.int64)
    label[member] = np.where(good[lab_m], new_id[lab_m], -1)
    kept = ground | keep_cell
    return Segmentation(ground, kept, label, int(good.sum()), int(member.sum() - keep_cell.sum()))
