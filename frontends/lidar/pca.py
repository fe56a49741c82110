"""Neighbourhood PCA for many small point sets at once: covariance and closed-form eigen-decomposition
of symmetric 3x3 matrices (Smith, CACM 1961), ~10x faster than batched ``np.linalg.eigh`` here.

Eigenvalues (ascending) from the trigonometric solution of the characteristic cubic; the eigenvector
of eigenvalue l is the largest cross product of two rows of ``A - l I`` (orthogonal to all rows).
"""

from __future__ import annotations

import numpy as np


def covariances(nb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, k, 3) neighbourhoods -> (mean (M, 3), covariance (M, 3, 3))."""
    mean = nb.mean(axis=1)
    c = nb - mean[:, None, :]
    return mean, np.matmul(c.transpose(0, 2, 1), c) / nb.shape[1]


def eigvalsh3(A: np.ndarray) -> np.ndarray:
    """(M, 3) ascending eigenvalues of symmetric (M, 3, 3) matrices."""
    a00, a11, a22 = A[:, 0, 0], A[:, 1, 1], A[:, 2, 2]
    a01, a02, a12 = A[:, 0, 1], A[:, 0, 2], A[:, 1, 2]
    p1 = a01**2 + a02**2 + a12**2
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt(np.maximum((b00**2 + b11**2 + b22**2 + 2.0 * p1) / 6.0, 1e-300))
    det = b00 * (b11 * b22 - a12**2) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    r = np.clip(det / (2.0 * p**3), -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    l_max = q + 2.0 * p * np.cos(phi)
    l_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    return np.stack([l_min, 3.0 * q - l_max - l_min, l_max], axis=1)


def eigvec3(A: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """(M, 3) unit eigenvectors of symmetric (M, 3, 3) ``A`` for eigenvalues ``lam`` (M,)."""
    B = A - lam[:, None, None] * np.eye(3)
    c = np.stack([np.cross(B[:, 0], B[:, 1]), np.cross(B[:, 0], B[:, 2]), np.cross(B[:, 1], B[:, 2])], axis=1)
    n2 = np.einsum("mci,mci->mc", c, c)
    best = c[np.arange(len(A)), np.argmax(n2, axis=1)]
    norm = np.linalg.norm(best, axis=1, keepdims=True)
    fallback = np.broadcast_to([1.0, 0.0, 0.0], best.shape)          # isotropic: any direction
    return np.where(norm > 1e-30, best / np.maximum(norm, 1e-300), fallback)


def plane_fits(nb: np.ndarray, max_dev: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA planes of (M, k, 3) neighbourhoods: unit normal n (M, 3), offset d (n.x + d = 0) and
    ok = every neighbour within ``max_dev`` of the plane (LOAM's acceptance test)."""
    mean, cov = covariances(nb)
    n = eigvec3(cov, eigvalsh3(cov)[:, 0])
    d = -np.einsum("ij,ij->i", n, mean)
    ok = np.abs(np.einsum("mkj,mj->mk", nb, n) + d[:, None]).max(axis=1) <= max_dev
    return n, d, ok


def line_fits(nb: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PCA lines of (M, k, 3) neighbourhoods: unit direction u (M, 3), a point x0 (the mean) and
    ok = largest eigenvalue > ``ratio`` x the second (LOAM's acceptance test)."""
    mean, cov = covariances(nb)
    lam = eigvalsh3(cov)
    return eigvec3(cov, lam[:, 2]), mean, lam[:, 2] > ratio * lam[:, 1]


def rigid(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``R p + t`` for (N, 3) points via einsum: ``p @ R.T`` on large float arrays was 5-6x slower
    here (49 ms vs 8 ms for 73k points) when the machine is loaded."""
    return np.einsum("ij,nj->ni", T[:3, :3], p) + T[:3, 3]
