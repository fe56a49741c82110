"""Vectorised triangle-mesh builders: swept tubes and oriented boxes.

A mesh part is ``(V (n, 3) float64, F (m, 3) int64, mat (m,) int16)``; :func:`concat` joins parts.
"""

from __future__ import annotations

import numpy as np

Part = tuple[np.ndarray, np.ndarray, np.ndarray]


def grid_faces(k: int, m: int, closed: bool) -> np.ndarray:
    """Triangles joining k rings of m vertices (ring-major order); ``closed`` joins vertex m-1 to 0."""
    mm = m if closed else m - 1
    ii, jj = np.meshgrid(np.arange(k - 1), np.arange(mm), indexing="ij")
    a = ii * m + jj
    b = ii * m + (jj + 1) % m
    c = a + m
    d = b + m
    tri = np.stack([np.stack([a, b, d], -1), np.stack([a, d, c], -1)], axis=2)
    return tri.reshape(-1, 3)


def tube(path: np.ndarray, n1: np.ndarray, n2: np.ndarray, profile: np.ndarray, mat: int | np.ndarray,
         closed_profile: bool = True, caps: bool = False) -> Part:
    """Sweep a 2-D ``profile`` (m, 2) along ``path`` (k, 3), profile axes ``n1``/``n2`` (k, 3) per ring.

    Vertex (i, j) = path[i] + profile[j, 0] * n1[i] + profile[j, 1] * n2[i]. ``mat`` is one id or
    one per face of the side grid. ``caps`` closes both ends with triangle fans (star-shaped profiles).
    """
    k, m = len(path), len(profile)
    V = (path[:, None, :] + profile[None, :, 0, None] * n1[:, None, :] + profile[None, :, 1, None] * n2[:, None, :])
    V = V.reshape(-1, 3)
    F = grid_faces(k, m, closed_profile)
    mats = np.broadcast_to(np.asarray(mat, dtype=np.int16), (len(F),)).copy()
    if caps:
        centres = np.stack([V[:m].mean(0), V[-m:].mean(0)])
        ci = len(V) + np.arange(2)
        j = np.arange(m)
        f0 = np.stack([np.full(m, ci[0]), (j + 1) % m, j], -1)
        f1 = np.stack([np.full(m, ci[1]), (k - 1) * m + j, (k - 1) * m + (j + 1) % m], -1)
        V = np.vstack([V, centres])
        F = np.vstack([F, f0, f1])
        mats = np.concatenate([mats, np.full(2 * m, mats[0] if len(mats) else 0, np.int16)])
    return V, F, mats


_BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
_BOX_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                       [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def boxes(centres: np.ndarray, axes: np.ndarray, half: np.ndarray, mat: int | np.ndarray) -> Part:
    """N oriented boxes: ``axes`` (N, 3, 3) with the box axes as columns, ``half`` (N, 3) half sizes."""
    centres = np.asarray(centres, float).reshape(-1, 3)
    n = len(centres)
    half = np.broadcast_to(np.asarray(half, float), (n, 3))
    local = _BOX_CORNERS[None] * half[:, None, :]  # (N, 8, 3)
    V = centres[:, None, :] + np.einsum("nij,nkj->nki", axes, local)
    F = (_BOX_FACES[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3)
    mats = np.repeat(np.broadcast_to(np.asarray(mat, np.int16), (n,)), 12)
    return V.reshape(-1, 3), F, mats


def concat(parts: list[Part]) -> Part:
    parts = [p for p in parts if len(p[1])]
    offs = np.cumsum([0] + [len(p[0]) for p in parts[:-1]])
    V = np.vstack([p[0] for p in parts])
    F = np.vstack([p[1] + o for p, o in zip(parts, offs, strict=True)])
    M = np.concatenate([p[2] for p in parts])
    return V, F, M
