"""Benchmark ``io``: read + decode a bag shaped like the paper's rig, as a real-time factor.

Synthesised (seeded numpy) into ``ctx.workdir``: a 10 Hz VLP-16-sized PointCloud2 (16 rings x
1800 azimuths = 28,800 points of a noisy 5 m x 4 m roadway, with ring and time fields), a
200 Hz IMU and a 30 Hz 1280x720 colour JPEG CompressedImage, 12 s (4 s with ``--quick``).
Reading = full iteration through :func:`lvio.datasets.open.open_dataset` with every image
decoded. Real-time factor = log seconds / wall seconds (higher is better); ``*_per_cpu`` = log
seconds per process CPU second (all threads), which the machine's load disturbs less.

**Camera stream.** Frames are JPEG quality 80 (``JPEG_QUALITY``): the default ``jpeg_quality``
of ROS's compressed_image_transport, which records sensor_msgs/CompressedImage in most robot logs.
The same log at quality 90 is read as a comparison (``*_q90``), so the input is never made easier
silently. Frame content: a smooth texture plus sigma-4 white sensor noise on every pixel, which
JPEG spends bits on; it is kept because it is pessimistic: 94 KB and 1.25-1.29 ms per frame (gray
1/2, one thread, cv2 5.1) at quality 80, against a median 65 KB and 0.99 ms (0.71-1.38 ms) for 44
frames spread over lvio's simulated roadway (datasets/sim, 1280x720) encoded the same way.

**The estimator's variant is ``read_rtf_gray_half``** (quality 80): the visual front end tracks
on grayscale images at half resolution (``image_mode="gray", image_reduce=2``, scaled inside the
JPEG decoder), so this is the read path ``lvio run`` needs; the >= 20x target on 2 cores applies
to it. Comparisons: ``read_rtf_gray_half_q90``, ``read_rtf_gray`` (full size), ``read_rtf``
(colour, full size), ``read_rtf_gray_half_inline`` (no decode threads), ``read_rtf_gray_half_mcap``
(the log as ROS2 mcap) and ``read_rtf_lidar_imu_only`` (the loader without JPEG decoding).

**CPU budget.** ``cpu_budget_gray_half[_q90]`` runs each stage of the read alone on one thread
(:func:`cpu_budget`: message reading, IMU rows, PointCloud2 deserialise + decode, CompressedImage
deserialise, JPEG decode) and reports CPU ms per log second; with 2 cores the wall real-time
factor cannot exceed 2000 / their sum. JPEG decoding is bound by the entropy (Huffman) decoding,
which the DCT scaling cannot skip (the same frames at 1/8: 0.97 ms), and is 86-87 % of the sum.

**Measured** (session 4, this 2-core machine shared with other jobs; 7 runs of ``lvio bench io``,
1-minute load 1.9-6.6): ``read_rtf_gray_half`` medians 12.9, 19.0, 20.5, 20.7, 21.0, 23.5 and
35.4x (median 20.7x): the target is met at the median, and the spread is the machine's load, not
the loader. ``read_rtf_gray_half_per_cpu`` 18.9-20.8 log s per CPU s, i.e. ~20x on a single core;
the 35.4x run had the second core free. CPU budget 47.8-54.1 ms per log s: JPEG 41.3-45.8
(1.38-1.53 ms per frame), PointCloud2 decode 5.1-6.4 (0.27-0.29 ms per 28.8k-point scan whose
bytes are in cache; the rest is the first touch of its 630 KB and of fresh output pages),
message reading 0.7-1.1 (rosbags' own reader: 8.2-8.7), IMU rows, PointCloud2 and
CompressedImage deserialisation 0.1-0.2 each. The main thread (reading, LiDAR and IMU decoding, ordering, thread
hand-off) spends 7.2-9.2 ms per log s; the two decode threads the rest. Quality 90:
``read_rtf_gray_half_q90`` 9.9-24.7x, 12.1-13.7 per CPU s, budget 73.7-86.6 ms (180 KB, 2.3-2.6 ms
per frame). LiDAR + IMU alone: 118-223x.
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
from lvio.datasets.bag_writer import write_bag
from lvio.datasets.images import ImageDecode, decode_compressed_image
from lvio.datasets.open import open_dataset
from lvio.datasets.pointcloud2 import decode_pointcloud2
from lvio.datasets.rosbag import RosbagDataset, _imu_row
from lvio.tools.bench import BenchContext, Measure

from lvio.records import Image, ImuBatch, LidarScan

ESTIMATOR_VARIANT = "read_rtf_gray_half"  # grayscale, half resolution: what the visual front end tracks on
JPEG_QUALITY = 80  # compressed_image_transport's default jpeg_quality: what most robot logs hold
COMPARISON_QUALITY = 90  # reported beside it, so the input is not made easier silently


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
    tic, cpu0, main0 = time.perf_counter(), time.process_time(), time.thread_time()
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
    n["main_thread_cpu_s"] = time.thread_time() - main0  # reading, LiDAR/IMU decoding, ordering
    if hasattr(ds, "close"):
        ds.close()
    return (t1 - t0), wall, n


def cpu_budget(path: Path, decode: ImageDecode) -> dict[str, float]:
    """CPU ms per log second of each stage of reading ``path`` (a bag), one stage at a time on one
    thread, with the loader's own functions: message reading (index + chunk slices), IMU rows,
    PointCloud2 deserialisation + decoding, CompressedImage deserialisation, JPEG decoding."""
    ds = RosbagDataset(path, image_mode=decode.mode, image_reduce=decode.reduce)
    t0, t1 = ds.time_range
    per_s = 1e3 / (t1 - t0)
    streams = ds._streams
    conns = [c for s in streams.values() for c in s.conns]
    kind = {id(c): s.kind for s in streams.values() for c in s.conns}
    out: dict[str, float] = {}
    tic = time.thread_time()
    items = [(kind[id(c)], raw) for c, _, raw in ds._messages(conns)]
    out["read_messages"] = (time.thread_time() - tic) * per_s
    by = {k: [raw for kk, raw in items if kk == k] for k in ("imu", "lidar", "camera")}
    tic = time.thread_time()
    rows = [_imu_row(raw, ds._is_ros1) for raw in by["imu"]]
    out["imu_rows"] = (time.thread_time() - tic) * per_s
    tic = time.thread_time()
    msgs = [ds._deserialize(raw, streams["lidar"].msgtype) for raw in by["lidar"]]
    out["pointcloud2_deserialize"] = (time.thread_time() - tic) * per_s
    tic = time.thread_time()
    scans = [decode_pointcloud2(m) for m in msgs]
    out["pointcloud2_decode"] = (time.thread_time() - tic) * per_s
    tic = time.thread_time()
    imgs = [ds._deserialize(raw, streams["camera"].msgtype) for raw in by["camera"]]
    out["image_deserialize"] = (time.thread_time() - tic) * per_s
    tic = time.thread_time()
    frames = [decode_compressed_image(m, "camera", decode) for m in imgs]
    out["jpeg_decode"] = (time.thread_time() - tic) * per_s
    out["jpeg_ms_per_frame"] = out["jpeg_decode"] / per_s / max(len(frames), 1) * 1e3
    out["jpeg_kb_per_frame"] = float(np.median([len(raw) for raw in by["camera"]])) / 1e3
    assert len(rows) == len(by["imu"]) and len(scans) == len(by["lidar"])
    del items, by, msgs, imgs, frames  # views of the mapped bag go before it is closed
    ds.close()
    return {k: round(v, 2) for k, v in out.items()}


def run(ctx: BenchContext) -> list[Measure]:
    seconds = 4.0 if ctx.quick else 12.0
    reps = 2 if ctx.quick else 3
    work = Path(ctx.workdir) / "io"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    tic = time.perf_counter()
    bag = write_bag(work / "bench.bag", synth_measurements(seconds, ctx.seed), fmt="bag", jpeg_quality=JPEG_QUALITY)
    write_s = time.perf_counter() - tic
    bag_q90 = write_bag(work / "bench_q90.bag", synth_measurements(seconds, ctx.seed), fmt="bag",
                        jpeg_quality=COMPARISON_QUALITY)
    mcap = write_bag(work / "bench_mcap", synth_measurements(seconds, ctx.seed), fmt="mcap", jpeg_quality=JPEG_QUALITY)
    gray_half = {"image_mode": "gray", "image_reduce": 2}
    variants = {  # name -> (log, jpeg quality, loader options)
        ESTIMATOR_VARIANT: (bag, JPEG_QUALITY, gray_half),  # what the estimator reads: the target
        "read_rtf_gray_half_q90": (bag_q90, COMPARISON_QUALITY, gray_half),  # same, frames at quality 90
        "read_rtf_gray": (bag, JPEG_QUALITY, {"image_mode": "gray"}),
        "read_rtf": (bag, JPEG_QUALITY, {}),  # colour, full size
        "read_rtf_gray_half_inline": (bag, JPEG_QUALITY, {**gray_half, "decode_threads": 0}),
        "read_rtf_gray_half_mcap": (mcap, JPEG_QUALITY, gray_half),
        "read_rtf_lidar_imu_only": (bag, JPEG_QUALITY, {"kinds": ["lidar", "imu"]}),  # without JPEG decoding
    }
    out = []
    for name, (path, quality, opts) in variants.items():
        samples, per_cpu, main_ms, counts = [], [], [], {}
        for _ in range(reps):
            log_s, wall, counts = _read_all(path, **dict(opts))
            samples.append(log_s / wall)
            per_cpu.append(log_s / counts["cpu_s"])
            main_ms.append(1e3 * counts["main_thread_cpu_s"] / log_s)
        out.append(Measure(name, samples, "x realtime", higher_is_better=True,
                           extra={"log_s": round(log_s, 3), **counts, "options": opts, "jpeg_quality": quality,
                                  "load_avg_1min": round(os.getloadavg()[0], 2),
                                  "bag_mb": round(sum(f.stat().st_size for f in Path(path).rglob("*"))
                                                  / 1e6 if Path(path).is_dir() else Path(path).stat().st_size / 1e6, 1),
                                  "main_thread_cpu_ms_per_log_s": round(float(np.median(main_ms)), 2),
                                  "target": ">= 20x on 2 cores" if name == ESTIMATOR_VARIANT else "comparison only",
                                  "estimator_variant": name == ESTIMATOR_VARIANT}))
        out.append(Measure(name + "_per_cpu", per_cpu, "log s / CPU s", higher_is_better=True,
                           extra={"meaning": "real-time factor per fully used core (all threads' CPU time)"}))
    for name, path, quality in (("cpu_budget_gray_half", bag, JPEG_QUALITY),
                                ("cpu_budget_gray_half_q90", bag_q90, COMPARISON_QUALITY)):
        budgets = [cpu_budget(path, ImageDecode("gray", 2)) for _ in range(reps)]
        stages = {k: round(float(np.median([b[k] for b in budgets])), 2) for k in budgets[0]}
        total = [sum(v for k, v in b.items() if not k.startswith("jpeg_") or k == "jpeg_decode") for b in budgets]
        out.append(Measure(name, total, "CPU ms / log s", extra={
            "stages_cpu_ms_per_log_s": stages, "jpeg_quality": quality, "load_avg_1min": round(os.getloadavg()[0], 2),
            "meaning": "sum of the stages, each run alone on one thread; 2 cores give at most 2000 / this x real time"}))
    out.append(Measure("write_rtf", [seconds / write_s], "x realtime", higher_is_better=True,
                       extra={"includes": "synthesis + JPEG encoding", "jpeg_quality": JPEG_QUALITY}))
    return out
