"""Benchmark ``io``: read + decode a bag shaped like the paper's rig, as a real-time factor.

Synthesised (seeded numpy) into ``ctx.workdir``: a 10 Hz VLP-16-sized PointCloud2 (16 rings x
1800 azimuths = 28,800 points of a noisy 5 m x 4 m roadway, with ring and time fields), a
200 Hz IMU and a 30 Hz 1280x720 colour JPEG CompressedImage (smooth texture + sensor noise,
quality 90), 12 s (4 s with ``--quick``). Reading = full iteration through
:func:`lvio.datasets.open.open_dataset` with every image decoded. Real-time factor = log
seconds / wall seconds (higher is better); ``*_per_cpu`` = log seconds per process CPU second
(all threads), which the machine's load disturbs less. Variants: ``read_rtf`` (images as stored:
colour, 2 decode threads), ``read_rtf_gray`` (grayscale, full size), ``read_rtf_gray_half``
(grayscale at 640x360, scaled inside the JPEG decoder: ``image_mode="gray", image_reduce=2``),
``read_rtf_inline_decode`` (colour, no decode threads), ``read_rtf_mcap`` (colour, the same log as
mcap) and ``read_rtf_lidar_imu_only`` (what the loader costs without JPEG decoding).

**The estimator's variant is ``read_rtf_gray_half``**: the visual front end tracks on grayscale
images at half resolution, so this is the read path ``lvio run`` needs; the >= 20x target on 2
cores applies to it. JPEG decoding is bound by the entropy (Huffman) decoding, which the DCT
scaling cannot skip: one frame of this log costs 2.7 ms CPU gray at 1/2, 3.3 ms gray at full size,
5.2 ms colour (cv2 4.x / libjpeg-turbo 3.1, one thread, measured here).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
from lvio.datasets.bag_writer import write_bag
from lvio.datasets.open import open_dataset
from lvio.tools.bench import BenchContext, Measure

from lvio.records import Image, ImuBatch, LidarScan

ESTIMATOR_VARIANT = "read_rtf_gray_half"  # grayscale, half resolution: what the visual front end tracks on


def roadway_scan(stamp: float, rng: np.random.Generator, n_az: int = 1800) -> LidarScan:
    """One VLP-16 sweep (16 x n_az points, -15..+15 deg) inside a 5 m wide, 4 m high box roadway."""
    elev = np.radians(np.linspace(-15.0, 15.0, 16))
    az = np.linspace(0.0, 2 * np.pi, n_az, endpoint=False)
    A, E = np.meshgrid(az, elev)  # (16, n_az)
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1)
    with np.errstate(divide="ignore"):
        ty = np.where(np.abs(d[..., 1]) > 1e-9, 2.5 / np.abs(d[..., 1]), np.inf)
        tz = np.where(d[..., 2] > 1e-9, 2.8 / d[..., 2], np.where(d[..., 2] < -1e-9, 1.2 / -d[..., 2], np.inf))
    r = np.minimum(np.minimum(ty, tz), 60.0) + rng.normal(0, 0.02, A.shape)
    xyz = (d * r[..., None]).reshape(-1, 3).astype(np.float32)
    ring = np.repeat(np.arange(16, dtype=np.int16)[:, None], n_az, 1).reshape(-1)
    t_off = np.tile((az / (2 * np.pi) * 0.1).astype(np.float32), 16)
    inten = rng.uniform(0, 100, len(xyz)).astype(np.float32)
    return LidarScan(stamp, xyz, inten, ring, t_off)


def synth_measurements(seconds: float, seed: int = 0, width: int = 1280, height: int = 720):
    """Yield the benchmark log's measurements in time order (streamed into the bag)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    base = 110 + 50 * np.sin(x / 37.0) * np.cos(y / 23.0) + 25 * np.sin((x + y) / 91.0)
    t0 = 1000.0
    n_imu = int(seconds * 200)
    t_imu = t0 + np.arange(n_imu) / 200.0
    gyro = rng.normal(0, 0.01, (n_imu, 3))
    accel = rng.normal(0, 0.05, (n_imu, 3)) + [0.0, 0.0, 9.81]
    t_lidar = t0 + np.arange(int(seconds * 10)) / 10.0
    t_cam = t0 + np.arange(int(seconds * 30)) / 30.0
    events = sorted([(t, 0) for t in t_lidar] + [(t, 1) for t in t_cam])
    i = 0
    for t, kind in events:
        j = int(np.searchsorted(t_imu, t, side="right"))
        if j > i:
            yield ImuBatch(t_imu[i:j], gyro[i:j], accel[i:j])
            i = j
        if kind == 0:
            yield roadway_scan(float(t), rng)
        else:
            shift = int((t - t0) * 90)
            g = np.roll(base, shift, axis=1) + rng.normal(0, 4, base.shape).astype(np.float32)
            img = np.clip(np.stack([g, 0.9 * g, 0.8 * g], -1), 0, 255).astype(np.uint8)
            yield Image(float(t), img, "bgr8")
    if i < n_imu:
        yield ImuBatch(t_imu[i:], gyro[i:], accel[i:])


def _read_all(path: Path, **options) -> tuple[float, float, dict]:
    """(log seconds, wall seconds, counts incl. process CPU seconds) of one full read."""
    kinds = options.pop("kinds", None)
    ds = open_dataset(path, **options)
    t0, t1 = ds.time_range
    n = {"scans": 0, "points": 0, "images": 0, "imu": 0}
    tic, cpu0 = time.perf_counter(), time.process_time()
    for m in ds.read(kinds=kinds):
        if isinstance(m, LidarScan):
            n["scans"] += 1
            n["points"] += len(m)
        elif isinstance(m, Image):
            n["images"] += 1
        else:
            n["imu"] += len(m)
    wall = time.perf_counter() - tic
    n["cpu_s"] = time.process_time() - cpu0  # all threads of this process
    return (t1 - t0), wall, n


def run(ctx: BenchContext) -> list[Measure]:
    seconds = 4.0 if ctx.quick else 12.0
    reps = 2 if ctx.quick else 3
    work = Path(ctx.workdir) / "io"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    tic = time.perf_counter()
    bag = write_bag(work / "bench.bag", synth_measurements(seconds, ctx.seed), fmt="bag")
    write_s = time.perf_counter() - tic
    mcap = write_bag(work / "bench_mcap", synth_measurements(seconds, ctx.seed), fmt="mcap")
    variants = {
        "read_rtf": (bag, {}),
        "read_rtf_gray": (bag, {"image_mode": "gray"}),
        "read_rtf_gray_half": (bag, {"image_mode": "gray", "image_reduce": 2}),  # what the estimator reads
        "read_rtf_inline_decode": (bag, {"decode_threads": 0}),
        "read_rtf_mcap": (mcap, {}),
        "read_rtf_lidar_imu_only": (bag, {"kinds": ["lidar", "imu"]}),  # the loader without JPEG decoding
    }
    out = []
    for name, (path, opts) in variants.items():
        samples, per_cpu, counts = [], [], {}
        for _ in range(reps):
            log_s, wall, counts = _read_all(path, **dict(opts))
            samples.append(log_s / wall)
            per_cpu.append(log_s / counts["cpu_s"])
        out.append(Measure(name, samples, "x realtime", higher_is_better=True,
                           extra={"log_s": round(log_s, 3), **counts, "options": opts,
                                  "load_avg_1min": round(os.getloadavg()[0], 2),
                                  "bag_mb": round(sum(f.stat().st_size for f in Path(path).rglob("*"))
                                                  / 1e6 if Path(path).is_dir() else Path(path).stat().st_size / 1e6, 1),
                                  "target": ">= 20x on 2 cores" if name == ESTIMATOR_VARIANT else "comparison only",
                                  "estimator_variant": name == ESTIMATOR_VARIANT}))
        out.append(Measure(name + "_per_cpu", per_cpu, "log s / CPU s", higher_is_better=True,
                           extra={"meaning": "real-time factor per fully used core (all threads' CPU time)"}))
    out.append(Measure("write_rtf", [seconds / write_s], "x realtime", higher_is_better=True,
                       extra={"includes": "synthesis + JPEG encoding"}))
    return out
