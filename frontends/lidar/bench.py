"""``lvio bench lidar``: the LiDAR front end's cost per VLP-16 scan (simulator) and LiDAR-only
odometry on the real BALM scans side by side with kiss-icp (same scans, same evaluation).

Measures (Measure.name):
- ``frontend_ms`` wall time of deskew + features + matching per sim scan (``frontend_cpu_ms``: process
  CPU time, robust to other jobs on the machine); ``deskew_ms`` / ``features_ms`` / ``match_ms``;
  ``add_keyframe_ms`` (map insertion + pre-fits, paid per keyframe, not per scan).
- ``balm_ate_m`` lvio LiDAR-only ATE RMSE against BALM's own poses (SE(3)-aligned), peer
  ``kiss_balm_ate_m`` (kiss-icp with its default voxel rule), and ms per scan for both.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
from lvio.datasets.pointcloud_folder import PointCloudFolder
from lvio.datasets.trajectory import Trajectory
from lvio.frontends.lidar.config import LidarConfig
from lvio.frontends.lidar.frontend import LidarFrontend
from lvio.frontends.lidar.odometry import LidarOnlyOdometry

SHARED_DATA = Path(os.environ.get("LVIO_SHARED_DATA", Path(__file__).resolve().parents[2].parent / "shared" / "data"))
BALM = SHARED_DATA / "lidar_scans" / "balm_first10"


def read_pose_matrices(path: str | Path) -> Trajectory:
    """BALM's ``alidarPose.csv``: one 4x4 pose per scan as 4 comma-separated lines; the last row
    carries the scan time in its 4th column (``0, 0, 0, t``)."""
    rows = np.loadtxt(path, delimiter=",", usecols=range(4)).reshape(-1, 4, 4)
    t = rows[:, 3, 3].copy()
    T = rows.copy()
    T[:, 3] = [0.0, 0.0, 0.0, 1.0]
    return Trajectory.from_matrices(t, T, name="balm", frame="lidar")


def ate(gt: Trajectory, est: Trajectory) -> float:
    """ATE RMSE (m) after SE(3) alignment, poses associated by index (same scans)."""
    from lvio.tools.metrics import evaluate

    est = Trajectory(gt.t, est.p, est.q)
    return float(evaluate(gt, est, align="se3", assoc="nearest").ape["rmse"])


def kiss_icp_poses(scans, voxel_size: float | None = None, max_range: float = 100.0) -> tuple[np.ndarray, list[float]]:
    """kiss-icp (pip ``kiss-icp``) on the same scans; voxel default = max_range / 100 as its pipeline does."""
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.data.max_range = max_range
    cfg.data.deskew = False
    cfg.mapping.voxel_size = voxel_size or max_range / 100.0
    k = KissICP(cfg)
    poses, ms = [], []
    for s in scans:
        t0 = time.perf_counter()
        k.register_frame(np.asarray(s.xyz, dtype=np.float64), np.zeros(len(s.xyz)))
        ms.append((time.perf_counter() - t0) * 1e3)
        poses.append(k.last_pose.copy())
    return np.stack(poses), ms


def balm_comparison(folder: str | Path = BALM, cfg: LidarConfig | None = None) -> dict:
    """lvio LiDAR-only odometry vs kiss-icp on BALM's 10 scans, both against BALM's poses."""
    folder = Path(folder)
    gt = read_pose_matrices(folder / "alidarPose_first10.csv")
    ds = PointCloudFolder(folder)
    scans = [ds[i] for i in range(len(ds))]
    odo = LidarOnlyOdometry(cfg or LidarConfig())
    ms = []
    for s in scans:
        t0 = time.perf_counter()
        odo.process(s)
        ms.append((time.perf_counter() - t0) * 1e3)
    lv = odo.trajectory
    kp, kms = kiss_icp_poses(scans)
    kt = Trajectory.from_matrices(gt.t, kp)
    return {"lvio_ate_m": ate(gt, lv), "kiss_ate_m": ate(gt, kt), "lvio_ms": ms, "kiss_ms": kms,
            "gt_path_m": gt.path_length, "n_scans": len(scans)}


def frontend_timing(n_scans: int = 40, preset: str = "roadway", start: int = 300) -> dict[str, list[float]]:
    """Per-scan stage timings of the front end on simulated VLP-16 scans (true-pose prediction,
    keyframe every scan), excluding the first scans that only fill the map."""
    from lvio.datasets.sim import make_sim

    ds = make_sim(preset, seed=0, camera=False)
    fe = LidarFrontend(LidarConfig(), ds.calibration.T_imu_lidar)
    out: dict[str, list[float]] = {k: [] for k in ("frontend_ms", "frontend_cpu_ms", "deskew_ms", "features_ms",
                                                  "match_ms", "add_keyframe_ms", "points")}
    for k in range(start, start + n_scans):
        scan = ds.scan(k)
        c0 = time.process_time()
        r = fe.process(scan, ds.pose_at)
        cpu = (time.process_time() - c0) * 1e3
        a0 = time.perf_counter()
        fe.add_keyframe(r, r.proposal.T_world_imu if r.proposal.ok else ds.pose_at(np.array([r.proposal.t]))[0])
        add_ms = (time.perf_counter() - a0) * 1e3
        if k >= start + 3:
            out["add_keyframe_ms"].append(add_ms)
            h = r.health
            out["frontend_ms"].append(h.ms_deskew + h.ms_features + h.ms_match)
            out["frontend_cpu_ms"].append(cpu)
            out["deskew_ms"].append(h.ms_deskew)
            out["features_ms"].append(h.ms_features)
            out["match_ms"].append(h.ms_match)
            out["points"].append(float(h.points_in))
    return out


def run(ctx) -> list:
    from lvio.tools.bench import Measure

    n = 15 if ctx.quick else 60
    t = frontend_timing(n)
    pts = float(np.median(t.pop("points")))
    out = [Measure(k, v, "ms", extra={"median_points_per_scan": pts, "target_ms": 30.0}) for k, v in t.items()]
    if BALM.exists():
        b = balm_comparison()
        out += [Measure("balm_ate_m", [b["lvio_ate_m"]], "m", peer="kiss_balm_ate_m",
                        extra={"gt_path_m": b["gt_path_m"], "scans": b["n_scans"]}),
                Measure("kiss_balm_ate_m", [b["kiss_ate_m"]], "m"),
                Measure("balm_ms_per_scan", b["lvio_ms"], "ms", peer="kiss_balm_ms_per_scan"),
                Measure("kiss_balm_ms_per_scan", b["kiss_ms"], "ms")]
    return out
