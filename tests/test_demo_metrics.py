"""The demo's drift figures on trajectories with a known error (no simulator)."""

from __future__ import annotations

import numpy as np
from lvio.datasets.trajectory import Trajectory
from lvio.tools.demo_cmd import along_track_drift, end_drift
from lvio.tools.metrics import evaluate


def _line(t, p, yaw=0.0):
    T = np.tile(np.eye(4), (len(t), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:, :3, 3] = p
    return Trajectory.from_matrices(t, T)


def test_end_drift_sees_a_climb_the_aligned_ate_hides():
    t = np.linspace(0, 50, 501)
    heading = np.radians(30)
    fwd = np.array([np.cos(heading), np.sin(heading), 0.0])
    gt = _line(t, 5 + t[:, None] * fwd, heading)                    # 50 m straight, flat
    est_p = 0.99 * t[:, None] * fwd + np.c_[0 * t, 0 * t, 0.04 * t]  # 1 % short, climbs 2 m
    est = _line(t, est_p, heading)                                   # starts at its own origin
    d = end_drift(gt, est)
    assert abs(d["distance_m"] - 50) < 1e-6
    assert abs(d["vertical_m"] - 2.0) < 1e-6 and abs(d["yaw_deg"]) < 1e-9
    assert abs(d["end_error_m"] - np.hypot(2.0, 0.5)) < 1e-6
    assert abs(d["end_error_pct"] - 100 * np.hypot(2.0, 0.5) / 50) < 1e-6
    a = along_track_drift(gt, est, 10.0, 40.0)
    assert abs(a["along_track_m"] + 0.3) < 1e-6 and abs(a["distance_m"] - 30) < 1e-6
    # a straight-line climb is a rotation away from the truth: the SE(3)-aligned ATE is a small fraction
    assert evaluate(gt, est, align="se3", assoc="interp").ape["rmse"] < 0.1 * d["end_error_m"]


def test_drift_plot_from_an_origin_aligned_evaluation(tmp_path):
    from lvio.tools.plots import plot_drift_from_start

    t = np.linspace(0, 20, 201)
    gt = _line(t, t[:, None] * np.array([1.0, 0, 0]))
    est = _line(t, t[:, None] * np.array([1.0, 0, 0.05]))
    res = evaluate(gt, est, align="origin", assoc="interp")
    assert abs((res.est_aligned.p - res.gt.p)[-1, 2] - 1.0) < 1e-9  # what the plot shows as "vertical"
    path = plot_drift_from_start(res, tmp_path / "drift.png")
    assert path.stat().st_size > 10_000
