"""Edge (line) and plane (surface) features.

Ring sensors (LOAM, Zhang & Singh RSS 2014; LIO-SAM practice, REFERENCES.md §2): on each ring's
sequence of kept points the range curvature

    c_i = ( sum_{j in [-5, 5], j != 0} r_{i+j} - 10 r_i )^2                                   (3)

marks edges (c > 1.0, the strongest <= 20 per sector of 6 per ring, non-maximum suppression over
+-5 neighbours, no ground points) and planes (c < 0.1). Points next to an occlusion (depth jump
> 0.3 m between neighbours < 10 columns apart: the far side's 5-6 points) and on beams nearly
parallel to the surface (|r_{i+-1} - r_i| > 0.02 r_i on both sides) are never features.
``silhouette_edges=False`` also keeps the *near* side of such a jump from being an edge: a silhouette
(the outline of a conveyor leg, a strap, a cable seen against the rib) is not a fixed line on the
object; which corner or tangent the beam grazes depends on where the sensor is, so a map built from
keyframes behind the robot and the scan after passing the object disagree along the roadway
(sim roadway, map from true poses, straps section: silhouettes made up 93 % of the edges; the LIO's
along-track error there went from -0.51 % to +0.07 %, curve -0.40 % -> -0.18 %).

Ring-free sensors: local k-NN PCA (Demantke et al. 2011) with eigenvalues l1 >= l2 >= l3:
surface variation l3/(l1+l2+l3) high (creases, corners; optionally linearity (l1-l2)/l1 high) -> edge;
planarity (l2-l3)/l1 high and variation low -> plane. Linearity is off by default: on patterned
scans (BALM's) linear neighbourhoods follow the scan lines, and matching them biased the pose by
~1 cm on the BALM scans (ATE 19 mm with, 2.8 mm without).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from lvio.frontends.lidar.pca import covariances, eigvalsh3
from lvio.frontends.lidar.range_image import RangeImage
from lvio.frontends.lidar.voxel import voxel_downsample
from scipy.ndimage import maximum_filter1d
from scipy.spatial import cKDTree


@dataclass
class FeatureStats:
    """What the extractor saw (for health)."""

    candidates: int = 0          # points where curvature was defined
    occluded: int = 0            # rejected by the occlusion test
    parallel: int = 0            # rejected by the parallel-beam test
    edge_raw: int = 0            # edges before down-sampling
    plane_raw: int = 0           # planes before down-sampling


def _window_any(mask: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """out[..., k] = any(mask[..., k+lo : k+hi+1]) along the last axis (zero padded)."""
    P = max(abs(lo), abs(hi)) + 1
    m = np.pad(mask.astype(np.int32), ((0, 0), (P, P)))
    cs = np.concatenate([np.zeros((m.shape[0], 1), np.int32), np.cumsum(m, axis=1)], axis=1)
    k = np.arange(mask.shape[1]) + P
    return (cs[:, k + hi + 1] - cs[:, k + lo]) > 0


def ring_features(img: RangeImage, kept: np.ndarray, ground: np.ndarray, cfg) -> tuple[np.ndarray, np.ndarray, FeatureStats]:
    """Indices (into the sweep's points) of edge and plane features, and stats. Equation (3)."""
    R, C = img.shape
    w = cfg.curvature_half_window
    order = np.argsort(~kept, axis=1, kind="stable")                 # kept cells first, column order
    cnt = kept.sum(axis=1)
    pos = np.arange(C)[None, :]
    valid = pos < cnt[:, None]
    r = np.where(valid, np.take_along_axis(img.range, order, 1), 0.0)
    col = order
    idx = np.take_along_axis(img.index, order, 1)
    gnd = np.take_along_axis(ground, order, 1) & valid
    cs = np.concatenate([np.zeros((R, 1)), np.cumsum(r, axis=1)], axis=1)
    inner = (pos >= w) & (pos < cnt[:, None] - w)
    k = np.clip(pos, w, C - w - 1)
    k = np.broadcast_to(k, (R, C))
    win = np.take_along_axis(cs, k + w + 1, 1) - np.take_along_axis(cs, k - w, 1)
    curv = np.where(inner, (win - (2 * w + 1) * r) ** 2, np.nan)

    # occlusion and parallel beams (LOAM section V-A)
    r_next = np.concatenate([r[:, 1:], np.zeros((R, 1))], axis=1)
    r_prev = np.concatenate([np.zeros((R, 1)), r[:, :-1]], axis=1)
    col_next = np.concatenate([col[:, 1:], col[:, -1:]], axis=1)
    near = (np.abs(col_next - col) < cfg.occlusion_max_column_gap) & inner
    jump = cfg.occlusion_depth_jump
    far_here = near & (r - r_next > jump)                             # this side is far: mark k-5..k
    far_next = near & (r_next - r > jump)                             # next side is far: mark k+1..k+6
    occluded = _window_any(far_here, 0, w) | _window_any(far_next, -(w + 1), -1)
    silhouette = _window_any(far_next, 0, w) | _window_any(far_here, -(w + 1), -1)   # the near side
    ratio = cfg.parallel_beam_ratio
    parallel = inner & (np.abs(r_prev - r) > ratio * r) & (np.abs(r_next - r) > ratio * r)
    usable = inner & ~occluded & ~parallel

    # edges: sector-wise strongest local maxima, never ground
    score = np.where(usable, curv, -np.inf)
    local_max = score >= maximum_filter1d(score, size=2 * w + 1, axis=1, mode="constant", cval=-np.inf)
    cand = usable & local_max & (curv > cfg.edge_threshold) & ~gnd
    if not cfg.silhouette_edges:
        cand &= ~silhouette
    span = np.maximum(cnt - 2 * w, 1)[:, None]
    sector = np.clip(((pos - w) * cfg.sectors) // span, 0, cfg.sectors - 1)
    rr, cc = np.nonzero(cand)
    gid = rr * cfg.sectors + sector[rr, cc]
    o = np.lexsort((-curv[rr, cc], gid))
    g_sorted = gid[o]
    rank = np.arange(len(o)) - np.searchsorted(g_sorted, g_sorted, side="left")
    pick = o[rank < cfg.max_edges_per_sector]
    edge_idx = idx[rr[pick], cc[pick]]
    edge_cell = np.zeros((R, C), dtype=bool)
    edge_cell[rr[pick], cc[pick]] = True
    plane_cell = usable & (curv < cfg.plane_threshold) & ~edge_cell
    plane_idx = idx[plane_cell]
    stats = FeatureStats(int(inner.sum()), int((occluded & inner).sum()), int(parallel.sum()),
                         len(edge_idx), len(plane_idx))
    return edge_idx, plane_idx, stats


def pca_features(points: np.ndarray, cfg) -> tuple[np.ndarray, np.ndarray, FeatureStats]:
    """Ring-free path: edge and plane points (M, 3) from k-NN PCA on a voxel-filtered cloud."""
    pts = voxel_downsample(points, cfg.ringfree_voxel)
    if len(pts) < cfg.ringfree_k + 1:
        return np.zeros((0, 3)), np.zeros((0, 3)), FeatureStats(len(pts))
    tree = cKDTree(pts)
    dist, nn = tree.query(pts, k=cfg.ringfree_k, distance_upper_bound=cfg.ringfree_radius)
    full = np.isfinite(dist[:, -1])
    nb = pts[np.where(np.isfinite(dist), nn, 0)[full]]                 # (M, k, 3)
    lam = eigvalsh3(covariances(nb)[1])[:, ::-1]                      # l1 >= l2 >= l3
    l1 = np.maximum(lam[:, 0], 1e-12)
    linearity = (lam[:, 0] - lam[:, 1]) / l1
    planarity = (lam[:, 1] - lam[:, 2]) / l1
    variation = lam[:, 2] / np.maximum(lam.sum(axis=1), 1e-12)
    is_edge = variation > cfg.ringfree_edge_variation
    if cfg.ringfree_linear_edges:
        is_edge |= linearity > cfg.ringfree_edge_linearity
    is_plane = ~is_edge & (planarity > cfg.ringfree_plane_planarity) & (variation < 0.5 * cfg.ringfree_edge_variation)
    cand = pts[full]
    stats = FeatureStats(int(full.sum()), 0, 0, int(is_edge.sum()), int(is_plane.sum()))
    return cand[is_edge], cand[is_plane], stats
