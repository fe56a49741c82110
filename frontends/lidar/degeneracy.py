"""Degeneracy of scan-to-map matching (Zhang, Kaess & Singh, ICRA 2016), normalised.

The Gauss-Newton information ``H = sum_i w_i J_i^T J_i`` (order [omega, v], body frame) is made
unit-free before its eigen-decomposition:

    H_n = D^-1 H D^-1 / sum_i w_i,   D = diag(L, L, L, 1, 1, 1)                               (4)

with ``L`` the median range of the matched points, so a rotation of ``omega`` is compared with the
translation ``L * omega`` it causes at that range, and eigenvalues lie in ~[0, 1] whatever the point
count (each point-to-plane row has a unit translation part). Eigen-directions with
``lambda < threshold`` are degenerate. The Gauss-Newton update is remapped onto the well-conditioned
subspace (Zhang's solution remapping, ``dx_n <- V_g V_g^T dx_n``), and the information handed to the
back end keeps only the well-conditioned part:

    I = (n_eff / sigma^2) D V_g (Lambda_g - threshold) V_g^T D,   n_eff = min(sum_i w_i, n_max)   (5)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Degeneracy:
    """eigenvalues (6,) ascending, normalised (4); eigenvectors (6, 6) columns in normalised
    coordinates [L*omega, v]; degenerate (6,) bool per eigenvalue; length_scale L (m)."""

    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    degenerate: np.ndarray
    length_scale: float
    threshold: float = 0.0

    @property
    def n_degenerate(self) -> int:
        return int(self.degenerate.sum())

    @property
    def _D(self) -> np.ndarray:
        return np.array([self.length_scale] * 3 + [1.0] * 3)

    def directions(self) -> np.ndarray:
        """(K, 6) unit degenerate directions in [omega (rad), v (m)] body coordinates."""
        V = self.eigenvectors[:, self.degenerate].T / self._D[None, :]
        return V / np.maximum(np.linalg.norm(V, axis=1, keepdims=True), 1e-12)

    def project(self, dx: np.ndarray) -> np.ndarray:
        """Solution remapping: drop the update's components along degenerate directions."""
        if not self.degenerate.any():
            return dx
        D = self._D
        Vg = self.eigenvectors[:, ~self.degenerate]
        return (Vg @ (Vg.T @ (D * dx))) / D

    def information(self, weight_sum: float, sigma: float, n_max: float,
                    pure_translation: float = 0.0, soft: float = 1.0) -> np.ndarray:
        """Equation (5): 6x6 information [omega, v] with no certainty along degenerate directions and a
        soft threshold ``lambda - threshold`` on the others, so a direction just above the threshold
        (weak, easily biased by a few wrong matches) is not handed over as certain; ``soft`` scales
        the subtracted threshold (``lambda - soft * threshold``, clipped at 0).

        ``pure_translation`` > 0: a degenerate direction whose translation part has at least this norm
        (of the unit 6-vector) also has its *pure* translation axis ``[0, t/|t|]`` projected out,
        ``I <- P I P`` with ``P = 1 - e e^T``: an eigenvector that mixes a little rotation into the
        along-roadway translation otherwise leaves information on that translation through the
        well-conditioned directions (the IMU pins the rotation, so it acts on the position)."""
        lam = np.where(self.degenerate, 0.0, np.maximum(self.eigenvalues - soft * self.threshold, 0.0))
        D = np.diag(self._D)
        Hn = self.eigenvectors @ np.diag(lam) @ self.eigenvectors.T
        n_eff = min(float(weight_sum), float(n_max))
        info = (n_eff / sigma**2) * (D @ Hn @ D)
        if pure_translation > 0:
            for d in self.directions():
                t = d[3:]
                if np.linalg.norm(t) >= pure_translation:
                    e = np.r_[np.zeros(3), t / np.linalg.norm(t)]
                    P = np.eye(6) - np.outer(e, e)
                    info = P @ info @ P
        return 0.5 * (info + info.T)


def analyse(H: np.ndarray, weight_sum: float, length_scale: float, threshold: float) -> Degeneracy:
    """Equation (4) and the eigen-analysis."""
    L = max(float(length_scale), 1e-3)
    Dinv = np.array([1 / L] * 3 + [1.0] * 3)
    Hn = (H * Dinv[:, None] * Dinv[None, :]) / max(float(weight_sum), 1e-12)
    lam, V = np.linalg.eigh(0.5 * (Hn + Hn.T))
    return Degeneracy(lam, V, lam < threshold, L, float(threshold))
