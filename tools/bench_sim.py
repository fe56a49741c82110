"""Benchmark ``sim``: how fast the simulator generates the roadway preset (real-time factor).

Measures simulated seconds per wall second for consecutive 1 s chunks of the roadway run
(all sensors, iterating ``SimDataset.read``), at the test camera resolution (320x180 @ 10 Hz),
at the full 1280x720 @ 30 Hz, and LiDAR + IMU only, serial and with 2 render processes
(``workers=2``); plus the cost of one LiDAR scan and one frame. Serial cases also report the
CPU-time real-time factor (simulated seconds per CPU second of this process, all its threads):
on a shared machine wall time depends on the other load, CPU time much less so.
Scene building (mesh + BVH, once per run) is reported separately in ``extra``.
Issue 3 targets: >= 1x real time at the test resolution, >= 0.3x at 1280x720.
Measured here (shared 2-core machine; the slice 20-26 s approaches the junction): 1280x720@30
CPU-time factor 0.38-0.40x at load ~4.5-5.5, 0.33x at load ~7.8 (CPU time too slows down when the
other load shares the cores); one frame 80-98 ms CPU; 320x180@10 1.9-2.3x; LiDAR + IMU 4.3-4.9x.
Same process, alternating 1 s chunks at load ~7: the session-1 code (no junction, no wire mesh)
0.259x, this code 0.344x (1.33x faster).
"""

from __future__ import annotations

import time

import numpy as np
from lvio.tools.bench import BenchContext, Measure


def _chunks(ds, t0: float, seconds: float) -> tuple[list[float], list[float]]:
    """Wall and CPU-time real-time factors of each 1 s chunk from t0 (everything ``read`` yields, rendered fresh)."""
    wall, cpu = [], []
    for k in range(int(seconds)):
        w, c = time.perf_counter(), time.process_time()
        n = sum(1 for _ in ds.read(t0 + k, t0 + k + 1.0))
        assert n > 0
        wall.append(1.0 / (time.perf_counter() - w))
        cpu.append(1.0 / max(time.process_time() - c, 1e-9))
    return wall, cpu


def _dataset(camera, seed: int, workers: int = 0):
    from lvio.datasets.sim import make_sim

    w = time.perf_counter()
    ds = make_sim("roadway", seed=seed, camera=camera, workers=workers)
    ds._cache_size = 1  # measure generation, not the cache
    build = time.perf_counter() - w
    w = time.perf_counter()
    ds.scan(0)  # BVH build
    if ds.camera is not None:
        ds.image(0)  # pixel rays
    if workers:
        sum(1 for _ in ds.read(0.0, 0.5))  # start the workers (each builds the scene)
    return ds, build, time.perf_counter() - w


def run(ctx: BenchContext) -> list[Measure]:
    quick = ctx.quick
    t0 = 20.0  # moving among arch sets, after the static start
    out: list[Measure] = []
    test_cam, full_cam = (320, 180, 10.0), (1280, 720, 30.0)
    cases = [("lidar+imu", False, 0, 4 if quick else 20), ("test cam 320x180@10", test_cam, 0, 4 if quick else 20),
             ("full cam 1280x720@30", full_cam, 0, 2 if quick else 6),
             ("test cam 320x180@10, 2 workers", test_cam, 2, 4 if quick else 20),
             ("full cam 1280x720@30, 2 workers", full_cam, 2, 2 if quick else 6)]
    for name, camera, workers, seconds in cases:
        ds, build, warm = _dataset(camera, ctx.seed, workers)
        rtf, cpu = _chunks(ds, t0, seconds)
        ds.close()
        target = None if camera is False else (1.0 if camera == test_cam else 0.3)
        out.append(Measure(f"roadway realtime factor, {name}", rtf, "x realtime", higher_is_better=True,
                           extra={"slice_s": [t0, t0 + seconds], "scene_build_s": round(build, 2),
                                  "first_call_s": round(warm, 2), "target": target, "workers": workers,
                                  "meets_target": None if target is None else bool(np.median(rtf) >= target)}))
        if workers:
            continue
        out.append(Measure(f"roadway CPU-time realtime factor, {name}", cpu, "x realtime", higher_is_better=True,
                           extra={"slice_s": [t0, t0 + seconds], "target": target,
                                  "meets_target": None if target is None else bool(np.median(cpu) >= target)}))
        if camera is False:
            w = []
            for k in range(5):
                a = time.perf_counter()
                ds.lidar.scan(300 + k)
                w.append(time.perf_counter() - a)
            out.append(Measure("one VLP-16 scan (28800 rays)", [x * 1e3 for x in w], "ms"))
        else:
            w, c, rays = [], [], []
            for k in range(5):
                a, b = time.perf_counter(), time.process_time()
                ds.camera.frame(700 + k)
                w.append(time.perf_counter() - a)
                c.append(time.process_time() - b)
                rays.append(ds.camera.info[700 + k].rays)
            px = ds.camera.render_shape[0] * ds.camera.render_shape[1]
            out.append(Measure(f"one frame {camera[0]}x{camera[1]}", [x * 1e3 for x in w], "ms",
                               extra={"cpu_ms_median": round(float(np.median(c)) * 1e3, 1),
                                      "rays_per_render_pixel": round(float(np.median(rays)) / px, 3)}))
    return out
