"""Benchmark ``eval``: APE + RPE of a 20k-pose trajectory, lvio vs evo side by side.

Same input, same work for both: nearest-timestamp association (max diff 0.01 s), Umeyama SE(3)
alignment, APE translation and RPE translation (delta 1 frame, consecutive pairs), statistics.
Measured twice: from in-memory trajectories, and from TUM files (read + evaluate). The extra
field records the relative difference of the two APE/RPE RMSEs (they must agree).
"""

from __future__ import annotations

import time

import numpy as np
from lvio.datasets.trajectory import Trajectory, read_tum, write_tum
from lvio.tools.bench import BenchContext, Measure
from lvio.tools.metrics import evaluate
from scipy.spatial.transform import Rotation

N_POSES = 20_000


def make_pair(n: int = N_POSES, seed: int = 0) -> tuple[Trajectory, Trajectory]:
    """A smooth 20 Hz roadway-like ground truth and a noisy, drifting, time-jittered estimate."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.05
    yaw = 0.3 * np.sin(t / 40.0) + np.cumsum(rng.normal(0, 2e-4, n))
    v = 1.0
    p = np.column_stack([np.cumsum(v * 0.05 * np.cos(yaw)), np.cumsum(v * 0.05 * np.sin(yaw)), 0.2 * np.sin(t / 30.0)])
    R = Rotation.from_euler("z", yaw[:, None])
    gt = Trajectory(t, p, R.as_quat(), "gt")
    drift = np.cumsum(rng.normal(0, 2e-3, (n, 3)), axis=0)
    Re = R * Rotation.from_rotvec(rng.normal(0, 5e-3, (n, 3)))
    est = Trajectory(t + rng.uniform(-2e-3, 2e-3, n), p + drift + rng.normal(0, 0.02, (n, 3)), Re.as_quat(), "est")
    return gt, est


def _lvio(gt: Trajectory, est: Trajectory) -> tuple[float, float]:
    r = evaluate(gt, est, "se3", "nearest", rpe_delta=1, rpe_unit="frames")
    return r.ape["rmse"], r.rpe["rmse"]


def _evo(ref, est) -> tuple[float, float]:
    from evo.core import metrics, sync

    r, e = sync.associate_trajectories(ref, est, max_diff=0.01)
    e.align(r)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    rpe = metrics.RPE(metrics.PoseRelation.translation_part, 1, metrics.Unit.frames)
    rpe.process_data((r, e))
    return ape.get_statistic(metrics.StatisticsType.rmse), rpe.get_statistic(metrics.StatisticsType.rmse)


def _time(fn, reps: int) -> tuple[list[float], tuple[float, float]]:
    out, samples = None, []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        samples.append(time.perf_counter() - t0)
    return samples, out


def run(ctx: BenchContext) -> list[Measure]:
    reps = 1 if ctx.quick else 3
    gt, est = make_pair(N_POSES, ctx.seed)
    f_gt, f_est = ctx.workdir / "eval_gt.tum", ctx.workdir / "eval_est.tum"
    write_tum(gt, f_gt)
    write_tum(est, f_est)
    own, own_val = _time(lambda: _lvio(gt, est), reps + 2)
    own_f, _ = _time(lambda: _lvio(read_tum(f_gt), read_tum(f_est)), reps)
    extra = {"poses": N_POSES, "ape_rmse_m": own_val[0], "rpe_rmse_m": own_val[1]}
    measures = [Measure("lvio APE+RPE 20k", own, "s", peer="evo APE+RPE 20k", extra=extra),
                Measure("lvio read+APE+RPE 20k", own_f, "s", peer="evo read+APE+RPE 20k")]
    try:
        from evo.core.trajectory import PoseTrajectory3D
        from evo.tools import file_interface
    except ImportError:  # evo is a dev/bench extra: the harness marks the peer missing
        return measures

    def to_evo(tr: Trajectory):
        return PoseTrajectory3D(tr.p, tr.q[:, [3, 0, 1, 2]], tr.t)

    ref_e, est_e = to_evo(gt), to_evo(est)
    peer, peer_val = _time(lambda: _evo(ref_e, est_e), reps)
    peer_f, _ = _time(lambda: _evo(file_interface.read_tum_trajectory_file(str(f_gt)),
                                   file_interface.read_tum_trajectory_file(str(f_est))), reps)
    extra["rel_diff_ape_rmse_vs_evo"] = abs(own_val[0] - peer_val[0]) / peer_val[0]
    extra["rel_diff_rpe_rmse_vs_evo"] = abs(own_val[1] - peer_val[1]) / peer_val[1]
    measures += [Measure("evo APE+RPE 20k", peer, "s", extra={"ape_rmse_m": peer_val[0], "rpe_rmse_m": peer_val[1]}),
                 Measure("evo read+APE+RPE 20k", peer_f, "s")]
    return measures
