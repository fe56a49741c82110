"""LiDAR factors for the smoother: a vectorised point-to-plane CustomFactor, or a pose prior.

Point-to-plane (one factor per keyframe, never one per point; REFERENCES §5): for body-frame points
``p_i``, world unit normals ``n_i`` and offsets ``d_i`` (plane ``n.x + d = 0``) the residual is

    r_i = n_i . (R p_i + t) + d_i,

with the right-perturbation Jacobian (gtsam Pose3 tangent order [omega, v])

    dr_i / d[omega, v] = [ (p_i x R^T n_i)^T , (R^T n_i)^T ].

Rows are whitened by ``sigma`` and re-weighted inside the callback (IRLS): row scale
``sqrt(w_i * psi(r_i / sigma))`` with the front end's weight ``w_i`` and a Huber weight ``psi``,
because a robust noise model on a stacked factor would weight the whole vector once.
Point-to-line correspondences arrive as planes (through the line and the point's residual direction),
so one residual form covers both classes.

Pose prior: the front end's absolute pose with its 6x6 information (body frame, [rot, trans]), whose
degenerate directions carry ~0 information; a small floor keeps it positive definite.
"""

from __future__ import annotations

import gtsam
import numpy as np


def huber_weights(r: np.ndarray, k: float) -> np.ndarray:
    """IRLS weights of the Huber loss on whitened residuals: 1 inside ``k``, ``k/|r|`` outside."""
    a = np.abs(r)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


def point_to_plane_residuals(T: np.ndarray, p: np.ndarray, n: np.ndarray, d: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (N,) and Jacobians (N, 6) of ``n.(R p + t) + d`` w.r.t. the right perturbation of T."""
    R, t = T[:3, :3], T[:3, 3]
    r = np.einsum("ij,ij->i", n, p @ R.T + t) + d
    nb = n @ R  # rows R^T n_i
    J = np.hstack([np.cross(p, nb), nb])
    return r, J


def select_correspondences(n_total: int, max_points: int, seed: int = 0) -> np.ndarray:
    """Deterministic subset (sorted indices) of at most ``max_points`` of ``n_total``."""
    if n_total <= max_points:
        return np.arange(n_total)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n_total, max_points, replace=False))


def point_to_plane_factor(key: int, p_imu: np.ndarray, n_world: np.ndarray, d_world: np.ndarray,
                          w: np.ndarray | None = None, sigma: float = 0.05, huber_k: float = 1.5
                          ) -> gtsam.CustomFactor:
    """One vectorised CustomFactor over all of a keyframe's correspondences (see module docstring)."""
    p = np.ascontiguousarray(p_imu, dtype=float)
    n = np.ascontiguousarray(n_world, dtype=float)
    d = np.ascontiguousarray(d_world, dtype=float)
    w0 = np.ones(len(p)) if w is None else np.clip(np.asarray(w, dtype=float), 0.0, None)
    model = gtsam.noiseModel.Unit.Create(len(p))

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        T = values.atPose3(this.keys()[0]).matrix()
        r, J = point_to_plane_residuals(T, p, n, d)
        rw = r / sigma
        s = np.sqrt(w0 * huber_weights(rw, huber_k))
        if H is not None:
            H[0] = J * (s / sigma)[:, None]
        return rw * s

    return gtsam.CustomFactor(model, [key], error)


def velocity_hold_factor(key_v0: int, key_v1: int, u_world: np.ndarray, sigma: float) -> gtsam.CustomFactor:
    """Constant velocity along a unit world direction ``u``: r = u . (v1 - v0) / sigma (1 residual).

    The motion model of a ground robot cruising along a roadway, used only along a direction in which
    the LiDAR is degenerate: there the IMU alone would dead-reckon the along-track position, and its
    slowly varying error (accelerometer bias, gravity leaking through a small attitude error) grows
    the position error quadratically; holding the velocity makes it grow linearly (KISS-ICP's
    constant-velocity model does the same implicitly).
    """
    u = np.asarray(u_world, dtype=float) / np.linalg.norm(u_world)
    model = gtsam.noiseModel.Unit.Create(1)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        k0, k1 = this.keys()
        dv = values.atVector(k1) - values.atVector(k0)
        if H is not None:
            H[0] = -u[None] / sigma
            H[1] = u[None] / sigma
        return np.array([u @ dv / sigma])

    return gtsam.CustomFactor(model, [key_v0, key_v1], error)


def velocity_along_prior_factor(key_v: int, u_world: np.ndarray, speed: float, sigma: float
                                ) -> gtsam.CustomFactor:
    """Prior on the velocity's component along a unit world direction: r = (u . v - speed) / sigma."""
    u = np.asarray(u_world, dtype=float) / np.linalg.norm(u_world)
    model = gtsam.noiseModel.Unit.Create(1)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list[np.ndarray] | None) -> np.ndarray:
        v = values.atVector(this.keys()[0])
        if H is not None:
            H[0] = u[None] / sigma
        return np.array([(u @ v - speed) / sigma])

    return gtsam.CustomFactor(model, [key_v], error)


def cap_information(information: np.ndarray, min_sigma_rot: float, min_sigma_pos: float) -> np.ndarray:
    """Cap a 6x6 [rot, trans] information so no direction is more certain than the given sigmas.

    In units where rotation is scaled by ``1/min_sigma_rot`` and translation by ``1/min_sigma_pos``
    (N = D^-1 I D^-1 with D = diag(1/sigma_min)), eigenvalues of N above 1 are clipped to 1. The
    eigenvectors, hence the degenerate directions (eigenvalue ~0), are kept. Scan-to-map estimates have
    errors correlated over scans (the map is built from them), so the raw ``J^T J / sigma^2`` overstates
    their certainty.
    """
    if min_sigma_rot <= 0 or min_sigma_pos <= 0:
        return information
    d = np.r_[np.full(3, 1 / min_sigma_rot), np.full(3, 1 / min_sigma_pos)]
    N = 0.5 * (information + information.T) / np.outer(d, d)
    evals, evecs = np.linalg.eigh(N)
    N = (evecs * np.clip(evals, 0.0, 1.0)) @ evecs.T
    return N * np.outer(d, d)


def pose_prior_factor(key: int, T_world_imu: np.ndarray, information: np.ndarray, floor: float = 1e-6,
                      scale: float = 1.0) -> gtsam.PriorFactorPose3:
    """Absolute pose factor with the front end's (degeneracy-aware) information, floored to stay PD."""
    info = 0.5 * (information + information.T) * scale
    evals, evecs = np.linalg.eigh(info)
    info = (evecs * np.maximum(evals, floor)) @ evecs.T
    return gtsam.PriorFactorPose3(key, gtsam.Pose3(T_world_imu), gtsam.noiseModel.Gaussian.Information(info))
