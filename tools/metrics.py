"""Trajectory accuracy: association, alignment, APE, RPE, KITTI relative error, statistics.

Pure functions on :class:`~lvio.datasets.trajectory.Trajectory` and numpy arrays (no I/O, no
plots; vectorised, no Python loop over poses). Conventions follow evo (Grupp 2017) so that the
numbers can be cross-checked, and the TUM RGB-D benchmark (Sturm et al., IROS 2012):

- APE at pose i: ``E_i = T_est,i^-1 T_gt,i`` (Kuemmerle et al. 2009); translation part
  ``|p_est,i - p_gt,i|``, rotation part the angle of ``R_E``, "full" ``||E_i - I||_F``.
- RPE for a pair (i, j): ``E_ij = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)`` with Q ground truth and P the
  estimate (Sturm 2012, eq. 1 of the RPE definition).
- Alignment: Umeyama (1991) least squares SE(3)/Sim(3) on the associated positions.
- KITTI relative error (Geiger et al., CVPR 2012 devkit): segments of 100..800 m starting every
  10 frames; translation error in %, rotation error in deg/100 m.

Quick use (``lvio eval`` and ``lvio compare`` call the same)::

    from lvio.tools.metrics import evaluate
    res = evaluate(gt, est, align="se3", assoc="interp", rpe_delta=1.0, rpe_unit="m")
    res.ape["rmse"], res.rpe["rmse"], res.alignment.scale, res.to_json()
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
from lvio.datasets.trajectory import Trajectory
from scipy.spatial.transform import Rotation

from lvio.errors import DataError

STAT_KEYS = ("rmse", "mean", "median", "std", "min", "max", "sse", "n")
ALIGN_METHODS = ("se3", "sim3", "origin", "none")
ASSOC_MODES = ("interp", "nearest")
RPE_UNITS = ("frames", "m", "s")


# ------------------------------------------------------------------------------- statistics


def statistics(errors: np.ndarray) -> dict[str, float]:
    """RMSE, mean, median, STD (population, as evo), min, max, SSE and count of ``errors``."""
    e = np.asarray(errors, dtype=float).reshape(-1)
    if e.size == 0:
        raise DataError("no errors to summarise (empty association or no RPE pairs)", "metrics",
                        "check the time overlap, --max-diff/--max-gap, or use a smaller RPE delta")
    sse = float(np.dot(e, e))
    return {"rmse": float(np.sqrt(sse / e.size)), "mean": float(np.mean(e)), "median": float(np.median(e)),
            "std": float(np.std(e)), "min": float(np.min(e)), "max": float(np.max(e)), "sse": sse, "n": int(e.size)}


# ------------------------------------------------------------------------------ association


@dataclass
class Association:
    """Pose pairs at common times. ``gt`` and ``est`` have equal length; ``est.t`` keeps the
    estimate's clock. ``gt_index``/``est_index``: source rows (``gt_index`` is the lower bracket
    in interpolation mode)."""

    gt: Trajectory
    est: Trajectory
    mode: str
    est_index: np.ndarray
    gt_index: np.ndarray
    n_gt: int
    n_est: int
    offset: float = 0.0
    max_diff: float = 0.0
    max_gap: float = 0.0

    @property
    def n(self) -> int:
        return len(self.est)

    def summary(self) -> dict:
        return {"mode": self.mode, "pairs": self.n, "n_gt": self.n_gt, "n_est": self.n_est, "offset_s": self.offset,
                "max_diff_s": self.max_diff if self.mode == "nearest" else None,
                "max_gap_s": self.max_gap if self.mode == "interp" else None}


def nearest_indices(t_short: np.ndarray, t_long: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``t_short`` the index of the nearest of sorted ``t_long`` within ``max_diff``.

    Reproduces ``evo.core.sync.matching_time_indices`` (sorted branch) exactly, ties included:
    the upper neighbour wins only when strictly closer.
    """
    t_short = np.asarray(t_short, float)
    t_long = np.asarray(t_long, float)
    if len(t_long) == 0 or len(t_short) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    inside = (t_short >= t_long[0] - max_diff) & (t_short <= t_long[-1] + max_diff)
    idx = np.minimum(np.searchsorted(t_long, t_short, side="right"), len(t_long) - 1)
    diff_ub = t_long[idx] - t_short
    diff_lb = np.where(idx > 0, t_short - t_long[np.maximum(idx - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = inside & (take_ub | take_lb)
    best = np.where(take_ub, idx, idx - 1)
    return np.flatnonzero(ok), best[ok]


def interpolate(traj: Trajectory, t: np.ndarray) -> Trajectory:
    """Poses of ``traj`` at times ``t`` (inside its span): linear in position, slerp in rotation."""
    t = np.asarray(t, float)
    if len(traj) < 2:
        raise DataError("cannot interpolate a trajectory with fewer than two poses", traj.name or "trajectory")
    k = np.clip(np.searchsorted(traj.t, t, side="right"), 1, len(traj) - 1)
    t0, t1 = traj.t[k - 1], traj.t[k]
    dt = t1 - t0
    s = np.clip((t - t0) / np.where(dt > 0, dt, 1.0), 0.0, 1.0) * (dt > 0)  # repeated stamps: take the first
    p = traj.p[k - 1] + s[:, None] * (traj.p[k] - traj.p[k - 1])
    q0 = traj.q[k - 1]
    rel = _qmul(_qinv(q0), traj.q[k])
    rel *= np.where(rel[:, 3:] < 0, -1.0, 1.0)  # shortest arc
    v = np.linalg.norm(rel[:, :3], axis=1)
    half = np.arctan2(v, rel[:, 3]) * s  # half of the interpolated angle
    axis = rel[:, :3] / np.where(v > 0, v, 1.0)[:, None]
    step = np.column_stack([axis * np.sin(half)[:, None], np.cos(half)])
    return Trajectory(t, p, _qmul(q0, step), traj.name, traj.frame)


def associate(gt: Trajectory, est: Trajectory, mode: str = "interp", *, max_diff: float = 0.01,
              max_gap: float | None = None, offset: float = 0.0) -> Association:
    """Pair estimate poses with ground truth.

    - ``interp``: ground truth interpolated (SE(3): slerp + linear) at each estimate time
      ``t_est + offset`` inside the ground-truth span whose bracketing ground-truth samples are
      at most ``max_gap`` s apart (default: 5x the median ground-truth spacing).
    - ``nearest``: evo's association: the shorter trajectory's stamps pick the nearest stamp of
      the longer one within ``max_diff`` s (same pairs as ``evo.core.sync.associate_trajectories``).
    """
    if mode not in ASSOC_MODES:
        raise DataError(f"unknown association mode {mode!r}", "associate", f"choose from {ASSOC_MODES}")
    for tr, what in ((gt, "ground truth"), (est, "estimate")):
        if len(tr) == 0:
            raise DataError(f"{what} trajectory is empty", tr.name or what)
    te = est.t + offset
    where = f"{gt.name or 'ground truth'} vs {est.name or 'estimate'}"
    if mode == "nearest":
        if len(gt) >= len(est):  # evo: the estimate drives unless it has more poses
            ie, ig = nearest_indices(te, gt.t, max_diff)
        else:
            ig, ie = nearest_indices(gt.t, te, max_diff)
        if len(ie) == 0:
            raise DataError(f"no timestamps match within {max_diff} s (estimate {est.t[0]:.3f}..{est.t[-1]:.3f} s + offset "
                            f"{offset} s, ground truth {gt.t[0]:.3f}..{gt.t[-1]:.3f} s)", where,
                            "check the time offset/units or raise --max-diff")
        return Association(gt.subset(ig), est.subset(ie), mode, ie, ig, len(gt), len(est), offset, max_diff, 0.0)
    if len(gt) < 2:
        raise DataError("ground truth needs at least two poses to interpolate", gt.name or "ground truth",
                        "use --assoc nearest")
    if max_gap is None:
        max_gap = 5.0 * float(np.median(np.diff(gt.t)))
    k = np.searchsorted(gt.t, te, side="right")
    inside = (te >= gt.t[0]) & (te <= gt.t[-1])
    kk = np.clip(k, 1, len(gt) - 1)
    gap = gt.t[kk] - gt.t[kk - 1]
    exact = np.isin(te, gt.t)
    ok = inside & ((gap <= max_gap) | exact)
    ie = np.flatnonzero(ok)
    if len(ie) == 0:
        n_in = int(inside.sum())
        raise DataError(f"no estimate pose inside the ground truth ({n_in} of {len(est)} inside its span "
                        f"{gt.t[0]:.3f}..{gt.t[-1]:.3f} s; estimate {est.t[0]:.3f}..{est.t[-1]:.3f} s + offset {offset} s; "
                        f"max gap {max_gap:.3g} s)", where, "check the time offset/units or raise --max-gap")
    g = interpolate(gt, te[ie])
    g.t = est.t[ie].copy()
    return Association(g, est.subset(ie), mode, ie, kk[ie] - 1, len(gt), len(est), offset, 0.0, float(max_gap))


# -------------------------------------------------------------------------------- alignment


@dataclass
class Alignment:
    """``x_gt ~= scale * R @ x_est + t``, applied to poses as ``T' = [R R_i | s R p_i + t]``
    (evo's convention: the scale acts on positions only)."""

    type: str
    scale: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    n_used: int = 0

    def apply(self, traj: Trajectory) -> Trajectory:
        p = self.scale * traj.p @ self.R.T + self.t
        q = _qmul(Rotation.from_matrix(self.R).as_quat(), traj.q) if len(traj) else traj.q
        return Trajectory(traj.t, p, q, traj.name, traj.frame)

    def to_dict(self) -> dict:
        return {"type": self.type, "scale": float(self.scale), "rotation": self.R.tolist(),
                "translation": self.t.tolist(), "n_used": int(self.n_used)}


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares ``R, t, c`` with ``y_i ~= c R x_i + t`` for (N, 3) point sets.

    Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", IEEE PAMI 13(4), 1991: means eq. (34)-(35), variance eq. (36), covariance
    eq. (38), SVD and S eq. (39)/(43), rotation eq. (40), translation eq. (41), scale eq. (42).
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    n = len(x)
    if x.shape != y.shape or n < 3:
        raise DataError(f"alignment needs at least 3 associated poses, got {n}", "umeyama",
                        "check the time overlap or use --align origin/none")
    mx, my = x.mean(0), y.mean(0)                    # (34), (35)
    xc, yc = x - mx, y - my
    sigma_x = float(np.einsum("ij,ij->", xc, xc)) / n  # (36)
    cov = yc.T @ xc / n                              # (38)
    U, d, Vt = np.linalg.svd(cov)                    # (39)
    if np.count_nonzero(d > np.finfo(float).eps) < 2:
        raise DataError("the associated positions are (nearly) collinear or static: alignment is not determined",
                        "umeyama", "use --align origin or none, or a longer trajectory")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:     # (43)
        S[2, 2] = -1.0
    R = U @ S @ Vt                                   # (40)
    c = float(np.trace(np.diag(d) @ S) / sigma_x) if with_scale else 1.0  # (42)
    t = my - c * R @ mx                              # (41)
    return R, t, c


def align(gt: Trajectory, est: Trajectory, method: str = "se3", *, first_s: float | None = None,
          first_n: int | None = None) -> Alignment:
    """Alignment of associated ``est`` onto ``gt``: ``se3``/``sim3`` (Umeyama), ``origin``
    (first poses coincide: ``T = T_gt,0 T_est,0^-1``) or ``none``. ``first_s``/``first_n``:
    use only the pairs in the first seconds / first N pairs."""
    if method not in ALIGN_METHODS:
        raise DataError(f"unknown alignment {method!r}", "align", f"choose from {ALIGN_METHODS}")
    m = np.ones(len(est), bool)
    if first_s is not None:
        m &= est.t <= est.t[0] + first_s
    if first_n is not None:
        m &= np.arange(len(est)) < first_n
    n_used = int(m.sum())
    if method == "none":
        return Alignment("none", n_used=0)
    if method == "origin":
        T = gt.subset(slice(0, 1)).matrices()[0] @ np.linalg.inv(est.subset(slice(0, 1)).matrices()[0])
        return Alignment("origin", 1.0, T[:3, :3], T[:3, 3], 1)
    R, t, c = umeyama(est.p[m], gt.p[m], with_scale=(method == "sim3"))
    return Alignment(method, c, R, t, n_used)


_align = align  # evaluate() has an argument named align


# ---------------------------------------------------------------------------------- errors


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) xyzw quaternions (R(a b) = R(a) R(b))."""
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def _qinv(q: np.ndarray) -> np.ndarray:
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def _q_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle (rad, in [0, pi]) of unit quaternions: 2 atan2(|v|, |w|), accurate near 0 and pi."""
    return 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), np.abs(q[..., 3]))


def ape_errors(gt: Trajectory, est: Trajectory) -> dict[str, np.ndarray]:
    """Per-pose APE: ``trans`` (m), ``rot`` (deg), ``full`` (||E - I||_F, E = T_est^-1 T_gt)."""
    Tg, Te = gt.matrices(), est.matrices()
    Rg, Re = Tg[:, :3, :3], Te[:, :3, :3]
    dp = gt.p - est.p
    E = np.zeros_like(Tg)
    E[:, :3, :3] = np.einsum("nji,njk->nik", Re, Rg)
    E[:, :3, 3] = np.einsum("nji,nj->ni", Re, dp)
    E[:, 3, 3] = 1.0
    return {"trans": np.linalg.norm(est.p - gt.p, axis=1),
            "rot": np.degrees(_q_angle(_qmul(_qinv(est.q), gt.q))),
            "full": np.linalg.norm(E - np.eye(4), axis=(1, 2))}


def _nearest_forward(D: np.ndarray, delta: float) -> np.ndarray:
    """For each i, the first index j > i minimising |D[j] - D[i] - delta| (D non-decreasing),
    as ``numpy.argmin`` over ``D[i+1:]`` would pick; -1 for the last index."""
    n = len(D)
    i = np.arange(n - 1)
    target = D[:-1] + delta
    up = np.searchsorted(D, target, side="left")       # first with D >= target
    up = np.maximum(up, i + 1)
    lo = up - 1
    lo_first = np.searchsorted(D, D[np.maximum(lo, 0)], side="left")  # first of lo's value run
    lo_first = np.maximum(lo_first, i + 1)
    has_lo = lo >= i + 1
    up_c = np.minimum(up, n - 1)
    d_up = np.where(up < n, np.abs(D[up_c] - target), np.inf)
    d_lo = np.where(has_lo, np.abs(D[np.maximum(lo, 0)] - target), np.inf)
    up_first = np.searchsorted(D, D[up_c], side="left")
    up_first = np.maximum(up_first, i + 1)
    j = np.where(d_lo <= d_up, lo_first, up_first)
    return np.append(j, -1)


def rpe_pairs(traj: Trajectory, delta: float, unit: str = "frames", all_pairs: bool = False,
              rel_tol: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) of ``traj`` that are ``delta`` apart (evo's pair selection).

    ``frames``: j = i + delta (consecutive: i = 0, delta, 2 delta, ...). ``m`` (travelled
    distance) and ``s`` (time): consecutive pairs chain from pose 0, each j the first pose at
    least ``delta`` past i; all pairs take for every i the j closest to ``delta`` and keep it
    within ``rel_tol * delta``.
    """
    n = len(traj)
    if unit not in RPE_UNITS:
        raise DataError(f"unknown RPE unit {unit!r}", "rpe", f"choose from {RPE_UNITS}")
    if delta <= 0:
        raise DataError(f"RPE delta must be positive, got {delta}", "rpe")
    if unit == "frames":
        if float(delta) != int(delta):
            raise DataError(f"RPE delta in frames must be an integer, got {delta}", "rpe")
        d = int(delta)
        if all_pairs:
            i = np.arange(max(n - d, 0))
            return i, i + d
        ids = np.arange(0, n, d)
        return ids[:-1], ids[1:]
    if n < 2:
        return np.zeros(0, int), np.zeros(0, int)
    if unit == "m":
        D = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(traj.p, axis=0), axis=1))])
    else:
        D = traj.t - traj.t[0]
    if all_pairs:
        j = _nearest_forward(D, delta)[:-1]
        i = np.arange(n - 1)
        ok = np.abs(D[j] - D[i] - delta) <= delta * rel_tol
        return i[ok], j[ok]
    nxt = np.searchsorted(D, D + delta, side="left")  # first k with D[k] - D[i] >= delta
    nxt = np.maximum(nxt, np.arange(n) + 1)
    ids = _chain(nxt)
    return ids[:-1], ids[1:]


def _chain(nxt: np.ndarray) -> np.ndarray:
    """The sequence 0, nxt[0], nxt[nxt[0]], ... (< n), by pointer doubling: O(n log n), vectorised."""
    n = len(nxt)
    jump = np.append(np.minimum(nxt, n), n)   # jump[n] = n (absorbing)
    seq = np.array([0])
    while True:
        ext = jump[seq]
        ext = ext[ext < n]
        if ext.size == 0:
            return seq
        seq = np.concatenate([seq, ext])       # elements 0..2^k-1 steps -> 0..2^(k+1)-1 steps
        jump = jump[jump]                       # 2^(k+1) steps


def rpe_errors(gt: Trajectory, est: Trajectory, i: np.ndarray, j: np.ndarray) -> dict[str, np.ndarray]:
    """Per-pair RPE ``E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j)``: ``trans`` (m), ``rot`` (deg), ``full``."""
    Rg = Rotation.from_quat(gt.q).as_matrix()
    Re = Rotation.from_quat(est.q).as_matrix()
    # relative motions in the frame of pose i
    Rq = np.einsum("nji,njk->nik", Rg[i], Rg[j])
    tq = np.einsum("nji,nj->ni", Rg[i], gt.p[j] - gt.p[i])
    Rp = np.einsum("nji,njk->nik", Re[i], Re[j])
    tp = np.einsum("nji,nj->ni", Re[i], est.p[j] - est.p[i])
    E = np.zeros((len(i), 4, 4))
    E[:, :3, :3] = np.einsum("nji,njk->nik", Rq, Rp)
    E[:, :3, 3] = np.einsum("nji,nj->ni", Rq, tp - tq)
    E[:, 3, 3] = 1.0
    q_err = _qmul(_qinv(_qmul(_qinv(gt.q[i]), gt.q[j])), _qmul(_qinv(est.q[i]), est.q[j]))
    return {"trans": np.linalg.norm(tp - tq, axis=1), "rot": np.degrees(_q_angle(q_err)),
            "full": np.linalg.norm(E - np.eye(4), axis=(1, 2))}


def kitti_relative_error(gt: Trajectory, est: Trajectory, lengths=(100, 200, 300, 400, 500, 600, 700, 800),
                         step: int = 10) -> dict:
    """KITTI odometry error (Geiger 2012 devkit): for segments starting every ``step`` frames and
    each length L (m, along the ground truth), ``E = (P_a^-1 P_b)^-1 (Q_a^-1 Q_b)``; translation
    error |t_E|/L (reported in %), rotation error angle(R_E)/L (reported in deg/100 m).

    Returns ``{"t_err_pct", "r_err_deg_per_100m", "n_segments", "per_length": {L: {...}}}``;
    NaN values when the trajectory is shorter than every length.
    """
    D = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt.p, axis=0), axis=1))])
    first = np.arange(0, len(gt), step)
    L = np.asarray(lengths, float)
    a = np.repeat(first, len(L))
    Ls = np.tile(L, len(first))
    b = np.searchsorted(D, D[a] + Ls, side="right")  # first frame with D > D[a] + L (devkit)
    ok = b < len(gt)
    a, b, Ls = a[ok], b[ok], Ls[ok]
    out = {"t_err_pct": float("nan"), "r_err_deg_per_100m": float("nan"), "n_segments": int(len(a)), "per_length": {}}
    if len(a) == 0:
        return out
    e = rpe_errors(gt, est, a, b)  # |t_E| and angle(R_E) are the same for either order
    t_rel = e["trans"] / Ls
    r_rel = np.radians(e["rot"]) / Ls
    out["t_err_pct"] = float(100.0 * t_rel.mean())
    out["r_err_deg_per_100m"] = float(np.degrees(r_rel.mean()) * 100.0)
    for length in np.unique(Ls):
        m = Ls == length
        out["per_length"][float(length)] = {"t_err_pct": float(100.0 * t_rel[m].mean()),
                                            "r_err_deg_per_100m": float(np.degrees(r_rel[m].mean()) * 100.0),
                                            "n": int(m.sum())}
    return out


# --------------------------------------------------------------------------------- evaluate


@dataclass
class EvalResult:
    """Everything one evaluation produced. Stats dicts have :data:`STAT_KEYS`.

    ``ape``/``rpe``: translation (m); ``ape_rot``/``rpe_rot``: rotation angle (deg);
    ``ape_full``/``rpe_full``: ||E - I||_F. Per-pose arrays: ``t`` (estimate clock, s),
    ``distance`` (m along the associated ground truth), ``ape_errors``/``ape_rot_errors``;
    per-pair ``rpe_errors``/``rpe_rot_errors`` with ``rpe_i``/``rpe_j`` (indices into the
    associated poses). ``gt``/``est_aligned``: the associated, aligned trajectories.
    """

    ape: dict
    ape_rot: dict
    ape_full: dict
    rpe: dict
    rpe_rot: dict
    rpe_full: dict
    alignment: Alignment
    association: dict
    settings: dict
    t: np.ndarray
    distance: np.ndarray
    ape_errors: np.ndarray
    ape_rot_errors: np.ndarray
    rpe_errors: np.ndarray
    rpe_rot_errors: np.ndarray
    rpe_i: np.ndarray
    rpe_j: np.ndarray
    gt: Trajectory
    est_aligned: Trajectory
    kitti: dict | None = None
    frame: str = ""

    def to_dict(self, errors: bool = False) -> dict:
        d = {"ape": self.ape, "rpe": self.rpe, "alignment": self.alignment.to_dict(),
             "ape_rot_deg": self.ape_rot, "rpe_rot_deg": self.rpe_rot, "ape_full": self.ape_full,
             "rpe_full": self.rpe_full, "association": self.association, "settings": self.settings,
             "frame": self.frame or "as given"}
        if self.kitti is not None:
            d["kitti"] = {**{k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in self.kitti.items()},
                          "per_length": {str(k): v for k, v in self.kitti["per_length"].items()}}  # NaN -> null
        if errors:
            d["errors"] = {"t": self.t.tolist(), "distance": self.distance.tolist(), "ape": self.ape_errors.tolist(),
                           "ape_rot_deg": self.ape_rot_errors.tolist(), "rpe": self.rpe_errors.tolist(),
                           "rpe_i": self.rpe_i.tolist(), "rpe_j": self.rpe_j.tolist()}
        return d

    def to_json(self, errors: bool = False, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(errors), indent=indent, allow_nan=False)


def evaluate(gt: Trajectory, est: Trajectory, align: str = "se3", assoc: str = "interp", *,
             rpe_delta: float = 1.0, rpe_unit: str = "frames", rpe_all_pairs: bool = False,
             max_diff: float = 0.01, max_gap: float | None = None, offset: float = 0.0,
             align_first_s: float | None = None, kitti: bool = False,
             kitti_lengths=(100, 200, 300, 400, 500, 600, 700, 800)) -> EvalResult:
    """Associate, align, then APE and RPE of ``est`` against ``gt`` (see the module docstring).

    ``align``: se3 | sim3 | origin | none (``align_first_s``: only the first seconds);
    ``assoc``: interp | nearest (``max_diff`` for nearest, ``max_gap`` for interp, ``offset``
    added to the estimate's times); RPE over ``rpe_delta`` in ``rpe_unit`` (frames | m | s),
    consecutive or ``rpe_all_pairs``, pairs picked on the aligned estimate (as evo);
    ``kitti``: also the KITTI relative error over ``kitti_lengths`` (m).
    """
    # validate cheap arguments before any work
    if align not in ALIGN_METHODS:
        raise DataError(f"unknown alignment {align!r}", "evaluate", f"choose from {ALIGN_METHODS}")
    if rpe_unit not in RPE_UNITS:
        raise DataError(f"unknown RPE unit {rpe_unit!r}", "evaluate", f"choose from {RPE_UNITS}")
    a = associate(gt, est, assoc, max_diff=max_diff, max_gap=max_gap, offset=offset)
    al = _align(a.gt, a.est, align, first_s=align_first_s)
    est_al = al.apply(a.est)
    ape = ape_errors(a.gt, est_al)
    i, j = rpe_pairs(est_al, rpe_delta, rpe_unit, rpe_all_pairs)
    if len(i) == 0:
        raise DataError(f"RPE delta {rpe_delta} {rpe_unit} gives no pose pairs among {a.n} associated poses "
                        f"(path {est_al.path_length:.2f} m, {est_al.duration:.2f} s)", "evaluate",
                        "use a smaller --rpe-delta")
    rpe = rpe_errors(a.gt, est_al, i, j)
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(a.gt.p, axis=0), axis=1))])
    settings = {"align": align, "align_first_s": align_first_s, "assoc": assoc, "rpe_delta": rpe_delta,
                "rpe_unit": rpe_unit, "rpe_all_pairs": rpe_all_pairs, "kitti_lengths": [float(v) for v in kitti_lengths]}
    return EvalResult(
        ape=statistics(ape["trans"]), ape_rot=statistics(ape["rot"]), ape_full=statistics(ape["full"]),
        rpe=statistics(rpe["trans"]), rpe_rot=statistics(rpe["rot"]), rpe_full=statistics(rpe["full"]),
        alignment=al, association=a.summary(), settings=settings, t=a.est.t, distance=dist,
        ape_errors=ape["trans"], ape_rot_errors=ape["rot"], rpe_errors=rpe["trans"], rpe_rot_errors=rpe["rot"],
        rpe_i=i, rpe_j=j, gt=a.gt, est_aligned=est_al,
        kitti=kitti_relative_error(a.gt, est_al, kitti_lengths) if kitti else None,
        frame=est.frame or gt.frame)


__all__ = ["ALIGN_METHODS", "ASSOC_MODES", "RPE_UNITS", "STAT_KEYS", "Alignment", "Association", "EvalResult",
           "align", "ape_errors", "associate", "evaluate", "interpolate", "kitti_relative_error", "nearest_indices",
           "rpe_errors", "rpe_pairs", "statistics", "umeyama"]
