"""``lvio info``: end to end on EuRoC and on bags, damaged files give one clear line."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from lvio.datasets.bag_writer import BagWriter, write_bag
from lvio.datasets.open import open_dataset
from lvio.tools.bench_io import roadway_scan
from lvio.tools.info import build_report, gravity_check, stamp_stats

from lvio.records import Image, ImuBatch

T0 = 1_700_000_000.0


def _info(*args):
    return subprocess.run([sys.executable, "-m", "lvio", "info", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def _bag(path, seconds=3.0, gap=None, fmt="bag"):
    rng = np.random.default_rng(0)
    t = T0 + np.arange(int(seconds * 200)) / 200.0
    if gap is not None:
        t = t[(t < T0 + gap[0]) | (t >= T0 + gap[1])]
    acc = rng.normal(0, 0.05, (len(t), 3)) + [0.0, 9.81, 0.0]  # IMU mounted with +y up
    ms = [ImuBatch(t[i:i + 20], rng.normal(0, 0.01, (len(t[i:i + 20]), 3)), acc[i:i + 20])
          for i in range(0, len(t), 20)]
    ms += [roadway_scan(T0 + 0.1 * k, rng, 360) for k in range(int(seconds * 10))]
    ms += [Image(T0 + k / 15, rng.integers(0, 255, (36, 48), dtype=np.uint8), "mono8") for k in range(int(seconds * 15))]
    ms.sort(key=lambda m: m.stamp)
    return write_bag(path, ms, fmt=fmt)


def test_stamp_stats_and_gravity():
    t = np.r_[np.arange(0, 1, 0.01), np.arange(1.05, 2, 0.01)]
    st = stamp_stats(t)
    assert st["rate_hz"] == pytest.approx(100, rel=1e-6) and st["n_gaps"] == 1
    assert st["gaps"][0]["t"] == pytest.approx(0.99) and st["gaps"][0]["dt"] == pytest.approx(0.06)
    assert gravity_check(np.tile([0, 0, 9.81], (10, 1)))["verdict"].startswith("ok: +g on +z")
    assert gravity_check(np.tile([0, 0, -9.81], (10, 1)))["verdict"].startswith("sign")
    assert gravity_check(np.tile([0, 1.0, 0], (10, 1)))["verdict"].startswith("units")


def test_report_on_bag(tmp_path):
    path = _bag(tmp_path / "a.bag", gap=(1.0, 1.3))
    rep = build_report(open_dataset(path), "ros1")
    by = {s.kind: s for s in rep.streams}
    assert by["imu"].count == 600 - 60 and by["imu"].rate_hz == pytest.approx(200, rel=1e-3)
    assert by["imu"].n_gaps == 1 and by["imu"].gaps[0]["dt"] == pytest.approx(0.305, abs=1e-3)
    assert by["imu"].details["gravity"]["axis"] == "y" and by["imu"].details["gravity"]["verdict"].startswith("ok")
    lid = by["lidar"].details
    assert lid["points_per_scan"] == 16 * 360 and lid["time_field"] == "time" and lid["time_unit"] == "s"
    assert lid["ring"] == "field" and 0.09 < lid["sweep_s"] < 0.1
    assert by["lidar"].rate_hz == pytest.approx(10, rel=1e-3) and by["lidar"].n_gaps == 0
    cam = by["camera"].details
    assert (cam["width"], cam["height"], cam["encoding"]) == (48, 36, "mono8")
    assert any("gap" in p for p in rep.problems)


def test_info_cli_json_on_mcap(tmp_path):
    path = _bag(tmp_path / "m", fmt="mcap")
    r = _info(path, "--json", "--topics", "lidar=/velodyne_points")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["kind"] == "ros2" and [s["kind"] for s in rep["streams"]] == ["lidar", "imu", "camera"]
    assert rep["streams"][1]["count"] == 600


def test_info_truncated_bag_reports_readable_part(tmp_path):
    path = _bag(tmp_path / "full.bag")
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    r = _info(cut)
    assert r.returncode != 0
    assert "Traceback" not in r.stderr + r.stdout
    err = [line for line in r.stderr.splitlines() if "error" in line]
    assert len(err) == 1 and "cut.bag" in err[0] and "damaged" in err[0]
    rep = json.loads(_info(cut, "--json").stdout)
    counts = {s["kind"]: s["count"] for s in rep["streams"]}
    assert 0 < counts["imu"] < 600 and 0 < counts["lidar"] < 30  # the readable part, not nothing


def test_info_garbage_and_corrupted_files(tmp_path):
    junk = tmp_path / "junk.bag"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    r = _info(junk)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1 and "junk.bag" in r.stderr and "not a ROS1 bag" in r.stderr
    path = _bag(tmp_path / "ok.bag")
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid: mid + 2000] = np.random.default_rng(1).integers(0, 256, 2000, dtype=np.uint8).tobytes()
    bad = tmp_path / "bad.bag"
    bad.write_bytes(bytes(data))
    r = _info(bad)
    assert "Traceback" not in r.stderr + r.stdout and "bad.bag" in r.stderr and r.returncode == 1
    assert "imu" in r.stdout  # the rest is still reported
    d = _bag(tmp_path / "r2", fmt="db3", seconds=1.0)
    db3 = next(d.glob("*.db3"))
    db3.write_bytes(db3.read_bytes()[:3000])
    r = _info(d)
    assert r.returncode == 1 and "Traceback" not in r.stderr and str(d) in r.stderr


def test_info_corrupt_message_counted(tmp_path):
    with BagWriter(tmp_path / "c.bag") as w:
        rng = np.random.default_rng(0)
        for k in range(50):
            w.write_imu(ImuBatch(np.array([T0 + k * 0.005]), rng.normal(size=(1, 3)), rng.normal(size=(1, 3))))
        w.write_raw("/camera/image_raw", "sensor_msgs/msg/Image", b"\x01\x02\x03", T0 + 0.01)  # a torn message
        w.write_image(Image(T0 + 0.02, np.zeros((4, 4), np.uint8), "mono8"), "/camera/image_raw", image_format="raw")
        path = w.path
    ds = open_dataset(path)
    ms = list(ds.read())
    assert sum(len(m) for m in ms if isinstance(m, ImuBatch)) == 50
    assert sum(isinstance(m, Image) for m in ms) == 1 and ds.stats.n_corrupt >= 1
    r = _info(path, "--check")
    assert r.returncode == 1 and "c.bag" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("as_json", [False, True])
def test_info_euroc_end_to_end(shared, as_json):
    root = shared("euroc_v101_micro")
    r = _info(root, *(["--json"] if as_json else []))
    assert r.returncode == 0, r.stderr
    if as_json:
        rep = json.loads(r.stdout)
        by = {s["kind"]: s for s in rep["streams"]}
        assert by["camera"]["count"] == 95 and by["imu"]["count"] == 29120
        assert by["camera"]["details"]["width"] == 752 and by["camera"]["details"]["encoding"] == "mono8"
        assert by["imu"]["rate_hz"] == pytest.approx(200, rel=1e-3) and by["imu"]["n_gaps"] == 0
        assert by["imu"]["details"]["gravity"]["verdict"].startswith("ok")
        assert rep["calibration"]["T_imu_cam"][0][3] == pytest.approx(-0.0216401454975)
    else:
        out = r.stdout
        assert "29120 msgs" in out and "95 msgs" in out and "752x480 mono8" in out and "200.0 Hz" in out
        assert "gravity ok" in out
