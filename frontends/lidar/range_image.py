"""Range-image projection of a ring sensor: row = ring, column = azimuth bin (REFERENCES.md §2)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RangeImage:
    """A ``rings x columns`` grid of one sweep.

    range: (R, C) float64 metres, ``inf`` where empty. index: (R, C) int64 index into the sweep's
    points, -1 where empty. elevation: (R,) mean elevation of each ring (rad; NaN for an empty ring).
    """

    range: np.ndarray
    index: np.ndarray
    elevation: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return self.index >= 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.range.shape


def project(xyz: np.ndarray, ring: np.ndarray, n_rings: int, n_columns: int,
            keep: np.ndarray | None = None) -> RangeImage:
    """Project points into the grid; when two points share a cell the nearer one wins.

    ``keep``: optional (N,) bool mask of points allowed into the image (range gate)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    r = np.linalg.norm(xyz, axis=1)
    ring = np.asarray(ring).astype(np.int64)
    ok = (ring >= 0) & (ring < n_rings) & np.isfinite(r)
    if keep is not None:
        ok &= keep
    sel = np.flatnonzero(ok)
    az = np.arctan2(xyz[sel, 1], xyz[sel, 0])                        # (-pi, pi]
    col = np.floor((az + np.pi) * (n_columns / (2 * np.pi))).astype(np.int64) % n_columns
    cell = ring[sel] * n_columns + col
    rs = r[sel]
    rng = np.full(n_rings * n_columns, np.inf)
    np.minimum.at(rng, cell, rs)                                     # nearest point wins the cell
    idx = np.full(n_rings * n_columns, -1, dtype=np.int64)
    win = rs == rng[cell]
    idx[cell[win]] = sel[win]
    elev = np.arcsin(np.clip(xyz[sel, 2] / np.maximum(r[sel], 1e-9), -1, 1))
    cnt = np.bincount(ring[sel], minlength=n_rings).astype(float)
    elev_mean = np.bincount(ring[sel], weights=elev, minlength=n_rings) / np.where(cnt > 0, cnt, np.nan)
    return RangeImage(rng.reshape(n_rings, n_columns), idx.reshape(n_rings, n_columns), elev_mean)
