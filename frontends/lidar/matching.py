"""Scan-to-local-map matching: point-to-line and point-to-plane Gauss-Newton (LOAM, REFERENCES §2).

Association (k = 5 nearest map points): a plane is accepted when all neighbours lie within
``plane_max_dist`` of their PCA plane; a line when the neighbours' largest eigenvalue exceeds
``edge_eig_ratio`` times the second. ``association="knn"`` fits the query's own neighbours (LOAM);
``"map"`` (default) takes the fit pre-computed around the query's nearest map point (local_map). An edge residual is written as a plane through the line whose normal points from the
line to the point, so both classes share one residual ``r = n^T (R p + t) + d`` (world ``n, d``,
body point ``p``) and one Jacobian for the right perturbation ``T Exp([omega, v])``:

    dr/d[omega, v] = [ (p x R^T n)^T , (R^T n)^T ]                                            (6)

Robust weights: LOAM's ``s = 1 - 0.9 |r| / sqrt(|p|)`` at association (kept when ``s > min_weight``)
times a Cauchy IRLS weight ``1 / (1 + (r/c)^2)`` refreshed every iteration (``c = robust_scale``). Association is
refreshed whenever the pose moved noticeably since the last one; the update is remapped away from
the degenerate directions found at the first iteration (Zhang et al. 2016; see :mod:`degeneracy`),
while the reported eigenvalues and information come from the last iteration; iterations stop when
the update is below the convergence thresholds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from lvio.frontends.lidar.degeneracy import Degeneracy, analyse
from lvio.frontends.lidar.local_map import LocalMap
from lvio.frontends.lidar.pca import line_fits, plane_fits, rigid


@dataclass
class Correspondences:
    """Stacked point-to-plane residuals for a back-end factor: ``r_i = n_i . (T p_i) + d_i``.

    p_imu (N, 3) body points; n_world (N, 3) unit normals; d_world (N,) offsets; w (N,) robust
    weights; kind (N,) 0 = edge (plane through the line), 1 = plane."""

    p_imu: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    n_world: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    d_world: np.ndarray = field(default_factory=lambda: np.zeros(0))
    w: np.ndarray = field(default_factory=lambda: np.zeros(0))
    kind: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int8))

    def __len__(self) -> int:
        return len(self.d_world)

    def residuals(self, T_world_imu: np.ndarray) -> np.ndarray:
        q = rigid(T_world_imu, self.p_imu)
        return np.einsum("ij,ij->i", self.n_world, q) + self.d_world

    def jacobian(self, T_world_imu: np.ndarray) -> np.ndarray:
        """(N, 6) equation (6)."""
        Rn = np.einsum("ji,nj->ni", T_world_imu[:3, :3], self.n_world)     # R^T n per row
        return np.hstack([np.cross(self.p_imu, Rn), Rn])

    @staticmethod
    def concat(parts: list[Correspondences]) -> Correspondences:
        return Correspondences(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                                 ("p_imu", "n_world", "d_world", "w", "kind")))


@dataclass
class MatchResult:
    T_world_imu: np.ndarray
    correspondences: Correspondences
    iterations: int
    converged: bool
    residual_rms: float
    n_edge: int
    n_plane: int
    H: np.ndarray
    weight_sum: float
    degeneracy: Degeneracy | None
    associations: int


def _knn(tree, pts_map: np.ndarray, q: np.ndarray, k: int, max_dist: float) -> tuple[np.ndarray, np.ndarray]:
    """Neighbours (M, k, 3) of the queries whose k-th neighbour is within ``max_dist``, and that mask."""
    dist, nn = tree.query(q, k=k, distance_upper_bound=max_dist)
    ok = np.isfinite(dist[:, -1]) if k > 1 else np.isfinite(dist)
    return pts_map[nn[ok]], ok


def _weights(r: np.ndarray, p: np.ndarray) -> np.ndarray:
    return 1.0 - 0.9 * np.abs(r) / np.sqrt(np.maximum(np.linalg.norm(p, axis=1), 1e-6))


def _plane_rows(p, q, n, d, cfg) -> Correspondences:
    r = np.einsum("ij,ij->i", n, q) + d
    s = _weights(r, p)
    g = s > cfg.min_weight
    return Correspondences(p[g], n[g], d[g], s[g], np.ones(int(g.sum()), np.int8))


def _line_rows(p, q, u, x0, cfg) -> Correspondences:
    """Point-to-line as a plane through the line with the normal towards the point."""
    a = q - x0
    e = a - np.einsum("ij,ij->i", a, u)[:, None] * u                    # perpendicular from the line
    dist = np.linalg.norm(e, axis=1)
    fallback = np.cross(u, np.where(np.abs(u[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    n = np.where(dist[:, None] > 1e-6, e / np.maximum(dist, 1e-12)[:, None], fallback)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    d = -np.einsum("ij,ij->i", n, x0)
    s = _weights(dist, p)
    g = s > cfg.min_weight
    return Correspondences(p[g], n[g], d[g], s[g], np.zeros(int(g.sum()), np.int8))


def _class_rows(feats: np.ndarray, T: np.ndarray, tree, map_pts: np.ndarray, pre_fit, knn_fit, rows, cfg) -> Correspondences:
    """One feature class against its map: ``pre_fit`` = (a, b, ok) fitted around each map point ("map"), or
    None to fit each query's k nearest map points with ``knn_fit(nb) -> (a, b, ok)`` ("knn")."""
    q = rigid(T, feats)
    if pre_fit is not None:
        a, b, good = pre_fit
        dist, i = tree.query(q, k=1, distance_upper_bound=cfg.max_neighbour_dist)
        ok = np.isfinite(dist)
        ok[ok] = good[i[ok]]
        j = i[ok]
        return rows(feats[ok], q[ok], a[j], b[j], cfg)
    nb, ok = _knn(tree, map_pts, q, cfg.knn, cfg.max_neighbour_dist)
    a, b, good = knn_fit(nb)
    return rows(feats[ok][good], q[ok][good], a[good], b[good], cfg)


def associate(edges: np.ndarray, planes: np.ndarray, T: np.ndarray, lmap: LocalMap, cfg) -> Correspondences:
    """Correspondences of body-frame feature points at pose ``T`` against the local map.

    ``cfg.association == "knn"``: LOAM, fit a plane/line to each query's k nearest map points;
    ``"map"``: use the plane/line pre-fitted (same tests) around the query's nearest map point."""
    parts = []
    fits = lmap.fits if cfg.association == "map" else None
    if len(planes) and lmap.plane_tree is not None and len(lmap.planes) >= cfg.knn:
        parts.append(_class_rows(planes, T, lmap.plane_tree, lmap.planes,
                                 (fits.plane_n, fits.plane_d, fits.plane_ok) if fits is not None else None,
                                 lambda nb: plane_fits(nb, cfg.plane_max_dist), _plane_rows, cfg))
    if len(edges) and lmap.edge_tree is not None and len(lmap.edges) >= cfg.knn:
        parts.append(_class_rows(edges, T, lmap.edge_tree, lmap.edges,
                                 (fits.line_u, fits.line_x0, fits.line_ok) if fits is not None else None,
                                 lambda nb: line_fits(nb, cfg.edge_eig_ratio), _line_rows, cfg))
    return Correspondences.concat(parts) if parts else Correspondences()


def _cauchy(r: np.ndarray, c: float) -> np.ndarray:
    """IRLS weight of the Cauchy kernel rho(r) = c^2/2 log(1 + (r/c)^2); ``c <= 0`` disables it."""
    return np.ones_like(r) if c <= 0 else 1.0 / (1.0 + (r / c) ** 2)


def _exp(dx: np.ndarray) -> np.ndarray:
    return gtsam.Pose3.Expmap(dx).matrix()


def match(edges: np.ndarray, planes: np.ndarray, lmap: LocalMap, T0: np.ndarray, cfg) -> MatchResult:
    """Gauss-Newton from ``T0`` (the predicted pose) with degeneracy-aware updates."""
    T = np.array(T0, dtype=float)
    conv_rot, conv_t = np.radians(cfg.converge_rotation_deg), cfg.converge_translation
    corr, deg, remap, H, wsum = Correspondences(), None, None, np.zeros((6, 6)), 0.0
    moved_rot, moved_t = np.inf, np.inf
    converged, iterations, n_assoc = False, 0, 0
    for _ in range(cfg.max_iterations):
        iterations += 1
        if moved_rot > 10 * conv_rot or moved_t > 10 * conv_t or n_assoc == 0:
            corr = associate(edges, planes, T, lmap, cfg)
            n_assoc += 1
            moved_rot = moved_t = 0.0
        if len(corr) < 6:
            break
        r = corr.residuals(T)
        w = corr.w * _cauchy(r, cfg.robust_scale)
        J = corr.jacobian(T)
        Jw = J * w[:, None]
        H = J.T @ Jw
        g = Jw.T @ r
        wsum = float(w.sum())
        L = float(np.median(np.linalg.norm(corr.p_imu, axis=1)))
        deg = analyse(H, wsum, L, cfg.degeneracy_threshold)
        if remap is None or deg.n_degenerate > remap.n_degenerate:
            remap = deg                      # Zhang et al.: the first iteration's subspace (or a more degenerate one)
        damp = 1e-9 * np.trace(H) * np.eye(6)
        dx = remap.project(np.linalg.solve(H + damp, -g))
        T = T @ _exp(dx)
        nr, nt = float(np.linalg.norm(dx[:3])), float(np.linalg.norm(dx[3:]))
        moved_rot += nr
        moved_t += nt + nr * L
        if nr < conv_rot and nt < conv_t:
            converged = True
            break
    rms = float("nan")
    if len(corr):
        r = corr.residuals(T)
        corr.w = corr.w * _cauchy(r, cfg.robust_scale)             # hand the back end the final weights
        rms = float(np.sqrt(np.average(r**2, weights=corr.w))) if corr.w.sum() > 0 else float("nan")
    n_plane = int((corr.kind == 1).sum())
    return MatchResult(T, corr, iterations, converged, rms, len(corr) - n_plane, n_plane, H, wsum, deg, n_assoc)
