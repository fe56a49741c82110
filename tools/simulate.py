"""``lvio simulate``: write a simulated coal-mine roadway run (bag + ground truth + calibration + meshes)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from lvio.errors import ConfigError


def parse_camera(text: str) -> tuple[int, int, float]:
    """``WxH@HZ`` (e.g. ``1280x720@30``) -> (width, height, hz)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*@\s*([0-9.]+)\s*", text or "")
    if not m or int(m[1]) <= 0 or int(m[2]) <= 0 or float(m[3]) <= 0:
        raise ConfigError(f"camera must look like WIDTHxHEIGHT@HZ, got {text!r}", "--camera", "e.g. --camera 640x360@15")
    return int(m[1]), int(m[2]), float(m[3])


def configure(p: argparse.ArgumentParser) -> None:
    p.description = (
        "Simulate a coal-mine roadway run with ground truth (VLP-16 + 200 Hz IMU + low-light camera) and\n"
        "write DIR/<preset>.bag (or an mcap folder), groundtruth.tum (T_world_imu), calibration.yaml,\n"
        "scene.ply, reference_cloud.ply, preview.png, manifest.json and config.yaml.\n\n"
        "presets: tiny (~16 s, tests), corridor (62 m narrow corridor, doors, niches, a 1.6 m-radius corner taken at\n"
        "~0.5 rad/s), roadway (355 m, every named segment: smooth shotcrete (LiDAR-degenerate), dark, dust, stop,\n"
        "curves, slopes, a junction at 28 m: --set roadway.junction.enabled=false removes it).\n\n"
        "examples:\n"
        "  lvio simulate --preset tiny --out runs/sim_tiny\n"
        "  lvio simulate --preset roadway --out runs/roadway --no-camera          # LiDAR-inertial study\n"
        "  lvio simulate --preset roadway --out runs/roadway --workers 2          # render in 2 processes\n"
        "  lvio simulate --preset corridor --out runs/corr --camera 640x360@15 --format mcap\n"
        "  lvio simulate --preset tiny --out runs/t --set imu.noiseless=true --set lidar.range_sigma=0.01"
    )
    p.add_argument("--preset", choices=["tiny", "corridor", "roadway"], default="tiny")
    p.add_argument("--out", type=Path, required=True, help="output folder (created)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=["bag", "mcap"], default="bag", help="ROS1 .bag or ROS2 mcap folder")
    cam = p.add_mutually_exclusive_group()
    cam.add_argument("--camera", metavar="WxH@HZ", help="camera resolution and rate (default: the preset's)")
    cam.add_argument("--no-camera", action="store_true", help="LiDAR + IMU only")
    p.add_argument("--image-format", choices=["jpeg", "raw"], default="jpeg",
                   help="CompressedImage JPEG (default) or raw sensor_msgs/Image")
    p.add_argument("--no-bag", action="store_true", help="skip the bag (ground truth, meshes, preview only)")
    p.add_argument("--workers", type=int, default=0, metavar="N",
                   help="render scans/frames in N processes (same output; ~2x faster on 2 free cores)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. imu.noiseless=true (repeatable)")


def run(args: argparse.Namespace) -> int:
    from lvio.datasets.sim import sim_config
    from lvio.datasets.sim.dataset import SimDataset
    from lvio.datasets.sim.writer import write_outputs

    from lvio.runfolder import start_run

    camera = False if args.no_camera else (parse_camera(args.camera) if args.camera else True)
    cfg = sim_config(args.preset, args.seed, camera, args.sets)
    out = start_run(args.out, cfg, prefix=f"sim-{args.preset}")
    if args.workers < 0:
        raise ConfigError(f"--workers must be >= 0, got {args.workers}", "--workers")
    ds = SimDataset(cfg, workers=args.workers)
    try:
        rep = write_outputs(ds, out, fmt=args.format, image_format=args.image_format, bag=not args.no_bag)
    finally:
        ds.close()
    st = ds.stats()
    print(f"simulated {cfg.preset}: {st.length:.0f} m, {st.duration:.1f} s, {st.lidar_scans} scans, "
          f"{st.imu_samples} IMU samples, {st.camera_frames} frames, {st.triangles} triangles")
    for name, size in rep.files.items():
        print(f"  {out / name}  ({size / 1e6:.1f} MB)")
    if not args.no_bag:
        print(f"bag written at {rep.realtime_factor:.2f}x real time; total {rep.wall_s:.1f} s")
    return 0
