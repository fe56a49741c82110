"""Trajectories (time-stamped poses) and their file formats.

The one implementation of trajectory I/O in lvio: ground truth readers, lvio's own output and
the evaluation tools all use it. A :class:`Trajectory` holds poses ``T_world_body`` (the body
frame's pose in the world frame, i.e. it maps body points into the world).

Formats here: TUM text (``t tx ty tz qx qy qz qw``) and EuRoC/ASL CSV (``t[ns], p, q wxyz, ...``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lvio.errors import DataError


@dataclass
class Trajectory:
    """t: (N,) s; p: (N, 3) m; q: (N, 4) unit quaternions in **xyzw** order (scipy's)."""

    t: np.ndarray
    p: np.ndarray
    q: np.ndarray
    name: str = ""

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float)
        self.p = np.asarray(self.p, dtype=float).reshape(-1, 3)
        self.q = np.asarray(self.q, dtype=float).reshape(-1, 4)
        if not (len(self.t) == len(self.p) == len(self.q)):
            raise DataError(f"trajectory arrays disagree: {len(self.t)} times, {len(self.p)} positions, {len(self.q)} rotations",
                            self.name or "trajectory")
        n = np.linalg.norm(self.q, axis=1, keepdims=True)
        self.q = self.q / np.where(n > 0, n, 1.0)

    def __len__(self) -> int:
        return len(self.t)

    def matrices(self) -> np.ndarray:
        """(N, 4, 4) homogeneous poses T_world_body."""
        from scipy.spatial.transform import Rotation

        T = np.tile(np.eye(4), (len(self.t), 1, 1))
        if len(self.t):
            T[:, :3, :3] = Rotation.from_quat(self.q).as_matrix()
        T[:, :3, 3] = self.p
        return T

    @classmethod
    def from_matrices(cls, t: np.ndarray, T: np.ndarray, name: str = "") -> Trajectory:
        from scipy.spatial.transform import Rotation

        T = np.asarray(T, dtype=float).reshape(-1, 4, 4)
        q = Rotation.from_matrix(T[:, :3, :3]).as_quat() if len(T) else np.zeros((0, 4))
        return cls(np.asarray(t, dtype=float), T[:, :3, 3], q, name)


def _load_rows(path: Path, delimiter: str | None, min_cols: int) -> list[tuple[int, list[float]]]:
    if not path.exists():
        raise DataError("trajectory file not found", str(path), "check the path")
    rows: list[tuple[int, list[float]]] = []
    with path.open() as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#") or s[0].isalpha():
                continue
            parts = s.split(delimiter) if delimiter else s.replace(",", " ").split()
            try:
                vals = [float(x) for x in parts if x.strip() != ""]
            except ValueError:
                raise DataError(f"non-numeric value on line {lineno}: {s[:80]!r}", str(path),
                                "fix or remove the line") from None
            if len(vals) < min_cols:
                raise DataError(f"line {lineno} has {len(vals)} columns, expected {min_cols}: {s[:80]!r}", str(path))
            rows.append((lineno, vals))
    if not rows:
        raise DataError("trajectory file holds no poses", str(path))
    return rows


def read_tum(path: str | Path) -> Trajectory:
    """TUM text: ``t tx ty tz qx qy qz qw`` per line, ``#`` comments (time in s; ns auto-detected)."""
    path = Path(path)
    rows = _load_rows(path, None, 8)
    arr = np.array([v[:8] for _, v in rows])
    t = arr[:, 0]
    if np.median(np.abs(t)) > 1e14:  # nanoseconds since the epoch
        t = t * 1e-9
    return Trajectory(t, arr[:, 1:4], arr[:, 4:8], path.stem)


def read_asl_csv(path: str | Path) -> Trajectory:
    """EuRoC/ASL CSV: ``t[ns], px, py, pz, qw, qx, qy, qz[, ...]`` (extra columns ignored)."""
    path = Path(path)
    rows = _load_rows(path, ",", 8)
    arr = np.array([v[:8] for _, v in rows])
    t = arr[:, 0] * 1e-9 if np.median(np.abs(arr[:, 0])) > 1e12 else arr[:, 0]
    q_wxyz = arr[:, 4:8]
    return Trajectory(t, arr[:, 1:4], q_wxyz[:, [1, 2, 3, 0]], path.stem)


def write_tum(traj: Trajectory, path: str | Path, append: bool = False) -> None:
    """Write (or append) TUM text, 9 decimals for time, 6 for pose."""
    data = np.column_stack([traj.t, traj.p, traj.q])
    with Path(path).open("a" if append else "w") as f:
        np.savetxt(f, data, fmt=["%.9f"] + ["%.6f"] * 3 + ["%.9f"] * 4)
