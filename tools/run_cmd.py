"""``lvio run``: the estimator on a log, the simulator, or a folder of point clouds.

Outputs, appended as the run goes (an interrupted run keeps everything up to that point):
trajectory.tum (body = IMU frame, every scan; keyframes flagged in health.csv), health.csv (one row
per scan), map.ply (voxel map, rewritten every ``map_every`` keyframes), summary.json, config.yaml.
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
from lvio.datasets.trajectory import Trajectory

from lvio.calibration import Calibration
from lvio.config import load_config
from lvio.errors import DataError
from lvio.pipeline import Estimator, RunConfig, ScanHealth, ScanOutput
from lvio.progress import Progress
from lvio.runfolder import start_run

log = logging.getLogger(__name__)
CLOUD_EXT = {".pcd", ".ply", ".bin"}


# -- inputs ---------------------------------------------------------------------------------------
def is_cloud_folder(path: Path) -> bool:
    """A folder holding point-cloud files (PCD/PLY/KITTI .bin) and no log layout."""
    return path.is_dir() and not (path / "mav0").exists() and not (path / "metadata.yaml").exists() and any(
        p.suffix.lower() in CLOUD_EXT for p in path.iterdir())


def open_source(spec: str, seed: int = 0, sim_sets: list[str] | None = None):
    """``sim:PRESET`` -> in-memory simulator (camera off); else a log via ``open_dataset``."""
    if spec.startswith("sim:"):
        from lvio.datasets.sim import make_sim

        return make_sim(spec[4:], seed=seed, camera=False, overrides=sim_sets or None, imu_batch=10)
    path = Path(spec)
    if not path.exists():
        raise DataError("input not found", spec, "give a bag, an EuRoC folder, a folder of point clouds or sim:tiny")
    from lvio.datasets.open import open_dataset

    return open_dataset(path)


def ground_truth(ds, gt_file: str | None) -> Trajectory | None:
    if gt_file:
        from lvio.datasets import trajectory as tr

        reader = getattr(tr, "read_trajectory", None)
        return reader(gt_file) if reader else tr.read_tum(gt_file)
    get = getattr(ds, "ground_truth", None)
    return get() if callable(get) else None


# -- outputs --------------------------------------------------------------------------------------
@dataclass
class RunWriter:
    """Appends trajectory.tum / health.csv per scan and rewrites map.ply now and then."""

    folder: Path
    health_fields: list[str] = field(default_factory=lambda: [f.name for f in fields(ScanHealth)])

    def __post_init__(self) -> None:
        self.traj = (self.folder / "trajectory.tum").open("w")
        self.traj.write("# lvio trajectory: t tx ty tz qx qy qz qw, T_world_imu (body = IMU frame), every scan\n")
        self.health_f = (self.folder / "health.csv").open("w", newline="")
        self.health = csv.DictWriter(self.health_f, fieldnames=self.health_fields)
        self.health.writeheader()
        self.t: list[float] = []
        self.T: list[np.ndarray] = []

    def scan(self, out: ScanOutput) -> None:
        self.health.writerow(asdict(out.health))
        if np.all(np.isfinite(out.T_world_imu)):
            tr = Trajectory.from_matrices(np.array([out.t]), out.T_world_imu[None])
            np.savetxt(self.traj, np.column_stack([tr.t, tr.p, tr.q]), fmt=["%.9f"] + ["%.6f"] * 3 + ["%.9f"] * 4)
            self.t.append(out.t)
            self.T.append(out.T_world_imu)
        self.traj.flush()
        self.health_f.flush()

    def write_map(self, points: np.ndarray) -> None:
        from lvio._open3d import o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=float)))
        tmp = self.folder / "map.tmp.ply"
        o3d.io.write_point_cloud(str(tmp), pc)
        tmp.replace(self.folder / "map.ply")

    def trajectory(self) -> Trajectory:
        if not self.t:
            return Trajectory(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)), "lvio")
        return Trajectory.from_matrices(np.array(self.t), np.array(self.T), "lvio")

    def close(self) -> None:
        self.traj.close()
        self.health_f.close()


def _stats(x: list[float]) -> dict:
    a = np.asarray([v for v in x if np.isfinite(v)], dtype=float)
    if len(a) == 0:
        return {"n": 0}
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "mean": float(a.mean()),
            "max": float(a.max()), "n": int(len(a))}


def run_estimator(ds, calib: Calibration, cfg: RunConfig, folder: Path, gt: Trajectory | None = None,
                  viewer=None, duration: float | None = None, progress: bool = True) -> dict:
    """Run the LIO over ``ds`` writing into ``folder``; returns the summary (also summary.json)."""
    t0_log, t1_log = ds.time_range
    end = t1_log if duration is None else min(t1_log, t0_log + duration)
    est = Estimator(cfg, calib)
    writer = RunWriter(folder)
    fe_ms, sm_ms, tot_ms, statuses = [], [], [], {}
    wall0 = time.perf_counter()
    last_map = 0

    def handle(outs: list[ScanOutput]) -> None:
        nonlocal last_map
        for o in outs:
            writer.scan(o)
            statuses[o.health.status] = statuses.get(o.health.status, 0) + 1
            if o.lidar is not None:
                fe_ms.append(o.health.frontend_ms)
                tot_ms.append(o.health.total_ms)
            if o.keyframe:
                sm_ms.append(o.health.smoother_ms)
            if viewer is not None:
                viewer.log_scan(o, est)
            if cfg.map_every and est.n_keyframes - last_map >= cfg.map_every:
                writer.write_map(est.map_points())
                last_map = est.n_keyframes

    interrupted = False
    try:
        with Progress(t0_log, end, desc="lvio run", unit="msg", disable=None if progress else True) as bar:
            for m in ds.read(t0_log, end, kinds=["imu", "lidar"]):
                handle(est.add(m))
                bar.update(m.stamp)
            handle(est.finish())
    except KeyboardInterrupt:
        interrupted = True
    wall = time.perf_counter() - wall0
    writer.write_map(est.map_points())
    writer.close()
    span = end - t0_log
    summary = {
        "input": getattr(ds, "name", ""),
        "duration_s": span,
        "processing_s": wall,
        "realtime_factor": span / wall if wall > 0 else None,
        "scans": est.n_scans,
        "keyframes": est.n_keyframes,
        "smoother_resets": est.smoother.n_resets,
        "interrupted": interrupted,
        "init": None if est.init is None else {"still": est.init.still, "message": est.init.message,
                                               "roll_pitch_deg": list(est.init.roll_pitch_deg)},
        "status_counts": statuses,
        "lidar_frontend_ms": _stats(fe_ms),
        "smoother_ms": _stats(sm_ms),
        "per_scan_ms": _stats(tot_ms),
        "map_points": int(len(est.map_points())),
    }
    traj = writer.trajectory()
    if gt is not None and len(traj) > 2:
        summary["ate"] = evaluate_against(gt, traj)
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def evaluate_against(gt: Trajectory, est: Trajectory) -> dict:
    """ATE (SE(3)-aligned, interpolated GT at the estimate's times) with the evaluation tools."""
    from lvio.tools.metrics import evaluate

    res = evaluate(gt, est, align="se3", assoc="interp")
    return {"rmse": res.ape["rmse"], "mean": res.ape["mean"], "max": res.ape["max"], "n": res.ape["n"],
            "rot_rmse_deg": res.ape_rot["rmse"], "align": "se3"}


def run_lidar_only(ds, cfg: RunConfig, folder: Path, gt: Trajectory | None) -> dict:
    """A folder of point clouds without IMU: constant-velocity LiDAR-only odometry (LidarOnlyOdometry)."""
    from lvio.frontends.lidar.odometry import LidarOnlyOdometry
    from lvio.frontends.lidar.voxel import voxel_downsample

    odo = LidarOnlyOdometry(cfg.lidar)  # no calibration: the body frame is the LiDAR frame
    writer = RunWriter(folder)
    wall0 = time.perf_counter()
    ms, parts = [], []
    for m in ds.read(kinds=["lidar"]):
        step = odo.process(m)
        lh = step.result.health
        ms.append(lh.ms_total)
        T = step.T_world_imu
        h = ScanHealth(t=step.t, stamp=m.stamp, status=lh.status, keyframe=step.keyframe, n_points=len(m),
                       deskewed=lh.deskewed, lidar_ok=step.result.proposal.ok, lidar_status=lh.status,
                       lidar_warning=lh.warning, edges=lh.edge_features, planes=lh.plane_features,
                       correspondences=lh.corr_edge + lh.corr_plane, iterations=lh.iterations,
                       residual_rms=lh.residual_rms, n_degenerate=lh.n_degenerate, frontend_ms=lh.ms_total,
                       total_ms=lh.ms_total, x=T[0, 3], y=T[1, 3], z=T[2, 3])
        writer.scan(ScanOutput(step.t, T, step.keyframe, h, step.result))
        pts = step.result.features_imu.get("points", np.zeros((0, 3)))
        if step.keyframe and len(pts):
            parts.append(voxel_downsample(pts @ T[:3, :3].T + T[:3, 3], cfg.map_voxel))
    wall = time.perf_counter() - wall0
    writer.write_map(voxel_downsample(np.concatenate(parts), cfg.map_voxel) if parts else np.zeros((0, 3)))
    writer.close()
    t0, t1 = ds.time_range
    summary = {"input": getattr(ds, "name", ""), "mode": "lidar-only (no IMU): poses of the LiDAR frame",
               "duration_s": t1 - t0, "processing_s": wall, "scans": len(ms), "lidar_frontend_ms": _stats(ms),
               "realtime_factor": (t1 - t0) / wall if wall > 0 else None}
    traj = writer.trajectory()
    if gt is not None and len(traj) > 2:
        summary["ate"] = evaluate_against(gt, traj)
    (folder / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


# -- command --------------------------------------------------------------------------------------
def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Run the LiDAR-inertial estimator on a log (bag / EuRoC folder), the in-memory simulator, or a\n"
        "folder of point clouds (LiDAR-only). Writes trajectory.tum, map.ply, health.csv, summary.json and\n"
        "config.yaml into the run folder as it goes.\n\n"
        "examples:\n"
        "  lvio run sim:tiny --out runs/tiny                  # simulate + run + ATE vs ground truth\n"
        "  lvio run sim:corridor --rerun-save runs/c.rrd      # record the run for the rerun viewer\n"
        "  lvio run mine.bag --calib calib.yaml --gt gt.tum   # a real log with its calibration\n"
        "  lvio run ../shared/data/lidar_scans/balm_first10   # LiDAR-only odometry on a folder of clouds\n"
        "  lvio run sim:tiny --set smoother.lidar_factor=points --set keyframe.translation=0.3"
    )
    p.add_argument("source", metavar="LOG_OR_SIM", help="bag, EuRoC folder, folder of clouds, or sim:tiny|corridor|roadway")
    p.add_argument("--calib", help="calibration YAML (default: the one that comes with the log / simulator)")
    p.add_argument("--config", help="run configuration YAML (see config.yaml of any run folder)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--out", help="run folder (default runs/run-<time>)")
    p.add_argument("--gt", help="ground-truth trajectory (TUM / ASL CSV) for ATE in summary.json")
    p.add_argument("--seed", type=int, default=0, help="simulator seed (sim:...)")
    p.add_argument("--sim-set", action="append", default=[], metavar="KEY=VALUE", help="simulator override (sim:...)")
    p.add_argument("--duration", type=float, help="process only the first DURATION seconds of the log")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rerun", action="store_true", help="stream to a rerun viewer (spawns one)")
    g.add_argument("--rerun-save", metavar="FILE.rrd", help="record the run to an .rrd file")
    g.add_argument("--rerun-serve", action="store_true", help="serve a web viewer (headless machines)")


def make_viewer(args):
    if not (args.rerun or args.rerun_save or args.rerun_serve):
        return None
    from lvio.viewer import Viewer

    mode = "spawn" if args.rerun else ("save" if args.rerun_save else "serve")
    return Viewer(mode, args.rerun_save)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(RunConfig, args.config, args.set)
    src = Path(args.source)
    if not args.source.startswith("sim:") and is_cloud_folder(src):
        from lvio.datasets.pointcloud_folder import PointCloudFolder

        ds = PointCloudFolder(src)
        folder = start_run(args.out, cfg, prefix="run")
        s = run_lidar_only(ds, cfg, folder, ground_truth(ds, args.gt))
        _print_summary(s, folder)
        return 0
    ds = open_source(args.source, args.seed, args.sim_set)
    if "lidar" not in ds.sensors:
        raise DataError(f"lvio run needs LiDAR (and IMU); the log has {sorted(ds.sensors)}", args.source)
    if "imu" not in ds.sensors:
        log.warning("no IMU in %s: LiDAR-only odometry (constant-velocity model)", args.source)
        folder = start_run(args.out, cfg, prefix="run")
        s = run_lidar_only(ds, cfg, folder, ground_truth(ds, args.gt))
        _print_summary(s, folder)
        return 0
    calib = Calibration.from_yaml(args.calib) if args.calib else ds.calibration
    if calib is None:
        raise DataError("the log has no calibration", args.source, "give --calib FILE (T_imu_lidar, imu noise)")
    folder = start_run(args.out, cfg, prefix="run")
    calib.to_yaml(folder / "calibration.yaml")
    viewer = make_viewer(args)
    s = run_estimator(ds, calib, cfg, folder, ground_truth(ds, args.gt), viewer, args.duration)
    if viewer is not None:
        viewer.close()
    _print_summary(s, folder)
    return 0


def _print_summary(s: dict, folder: Path) -> None:
    line = f"lvio run: {s.get('scans', 0)} scans, {s['duration_s']:.1f} s of log in {s['processing_s']:.1f} s"
    if s.get("realtime_factor"):
        line += f" ({s['realtime_factor']:.1f}x real time)"
    fe = s.get("lidar_frontend_ms", {})
    if fe.get("n"):
        line += f", LiDAR front end {fe['median']:.1f} ms/scan median"
    if "ate" in s:
        line += f", ATE RMSE {s['ate']['rmse']:.3f} m"
    print(line)
    print(f"wrote {folder}/ (trajectory.tum, map.ply, health.csv, summary.json, config.yaml)")


__all__ = ["RunWriter", "evaluate_against", "open_source", "run_estimator", "run_lidar_only"]
