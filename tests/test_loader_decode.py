"""Loader gaps: reduced image decoding, zero header stamps, the fast IMU path, cut .db3 recovery."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from lvio.datasets.bag_writer import BagWriter, write_bag
from lvio.datasets.images import ImageDecode, decode_buffer, encode_compressed, reduce_image
from lvio.datasets.open import open_dataset
from lvio.datasets.rosbag import IMU, BagTopics, RosbagDataset, _imu_row
from lvio.tools.bench_io import roadway_scan

from lvio.calibration import CameraModel
from lvio.errors import ConfigError
from lvio.records import Image, ImuBatch, LidarScan

T0 = 1_700_000_000.0
FORMATS = ["bag", "db3", "mcap"]


def _blob(h: int, w: int, u: float, v: float, sigma: float = 2.5) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    return 20.0 + 200.0 * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma ** 2))


def _centroid(img: np.ndarray) -> tuple[float, float]:
    a = img.astype(np.float64) - np.median(img)
    a[a < 0] = 0
    y, x = np.mgrid[0:a.shape[0], 0:a.shape[1]]
    return float((a * x).sum() / a.sum()), float((a * y).sum() / a.sum())


@pytest.mark.parametrize("s", [2, 4, 8])
def test_reduced_decoding_keeps_the_pixel_grid(s):
    """A blob at (u, v) in the full image lands at ((u + 0.5) / s - 0.5, ...) after reduction,
    through the JPEG decoder's DCT scaling and through INTER_AREA on raw pixels alike."""
    u, v = 203.3, 131.7
    full = np.clip(_blob(240, 320, u, v, sigma=1.5 * s), 0, 255).astype(np.uint8)
    want = ((u + 0.5) / s - 0.5, (v + 0.5) / s - 0.5)
    raw = reduce_image(full, s)
    assert raw.shape == (240 // s, 320 // s)
    np.testing.assert_allclose(_centroid(raw), want, atol=0.02)
    _, jpg = encode_compressed(np.stack([full] * 3, -1), "jpeg", 100)
    for mode in ("gray", "color"):
        arr = decode_buffer(jpg, ImageDecode(mode, s))
        assert arr.shape[:2] == (240 // s, 320 // s) and (arr.ndim == 3) == (mode == "color")
        np.testing.assert_allclose(_centroid(arr if arr.ndim == 2 else arr[..., 1]), want, atol=0.05)
    cam = CameraModel(width=320, height=240, fx=300.0, fy=310.0, cx=u, cy=v)
    red = cam.scaled(s)
    assert (red.cx, red.cy) == pytest.approx(want)  # the principal point follows the same map


def test_odd_sizes_round_up_like_libjpeg():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (37, 50), dtype=np.uint8)
    _, jpg = encode_compressed(img, "jpeg", 95)
    _, png = encode_compressed(img, "png")
    for buf in (jpg, png):
        assert decode_buffer(buf, ImageDecode("gray", 4)).shape == (10, 13)  # ceil(37/4), ceil(50/4)
    r = reduce_image(img, 4)
    assert r.shape == (10, 13)
    assert r[0, 0] == pytest.approx(img[:4, :4].mean(), abs=0.5)  # a full block: the plain mean
    # the corner block holds row 36 and columns 48, 49; the edge row / column are replicated to fill 4 x 4
    assert r[-1, -1] == pytest.approx((float(img[-1, -2]) + 3.0 * img[-1, -1]) / 4, abs=0.5)
    assert CameraModel(width=50, height=37, cx=25.0, cy=18.0).scaled(4).width == 13


@pytest.mark.parametrize("fmt", FORMATS)
def test_bag_image_decode_options(tmp_path, fmt):
    y, x = np.mgrid[0:72, 0:96]
    bgr = np.stack([x * 2, y * 3, (x + y)], -1).astype(np.uint8)
    with BagWriter(tmp_path / ("b.bag" if fmt == "bag" else "b"), fmt) as w:
        w.write_image(Image(T0, bgr, "bgr8"), "/cam/compressed", jpeg_quality=95)
        w.write_image(Image(T0 + 0.1, bgr, "bgr8"), "/cam/raw", image_format="raw")
        w.write_image(Image(T0 + 0.2, bgr, "bgr8"), "/cam/png", image_format="png")
        path = w.path
    gray_full = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    for topic, tol in (("/cam/compressed", 4.0), ("/cam/raw", 1.0), ("/cam/png", 1.0)):  # 1: rounding order
        ds = RosbagDataset(path, BagTopics(camera=topic), image_mode="gray", image_reduce=2)
        (img,) = [m for m in ds.read() if isinstance(m, Image)]
        assert img.reduction == 2 and img.encoding == "mono8" and img.size == (48, 36)
        np.testing.assert_allclose(img.array.astype(float), cv2.resize(gray_full, (48, 36), interpolation=cv2.INTER_AREA),
                                   atol=tol)
    ds = open_dataset(path, image_mode="color", image_reduce=4)
    imgs = [m for m in ds.read() if isinstance(m, Image)]
    assert imgs and all(m.reduction == 4 and m.array.shape == (18, 24, 3) and m.encoding == "bgr8" for m in imgs)
    assert all(m.reduction == 1 for m in open_dataset(path).read() if isinstance(m, Image))
    with pytest.raises(ConfigError, match="image reduction 3"):
        open_dataset(path, image_reduce=3)
    with pytest.raises(ConfigError, match="image mode"):
        open_dataset(path, image_mode="grey")


def test_euroc_reduced_frames(shared):
    root = shared("euroc_v101_micro")
    from lvio.datasets.euroc import EurocDataset

    full = EurocDataset(root)
    half = EurocDataset(root, image_mode="gray", image_reduce=2)
    a, b = full.image(3), half.image(3)
    assert a.size == (752, 480) and b.size == (376, 240) and (a.reduction, b.reduction) == (1, 2)
    np.testing.assert_allclose(b.array.astype(float), reduce_image(a.array, 2), atol=0.51)
    cam = half.calibration.camera.scaled(b.reduction)
    assert (cam.width, cam.height) == b.size and cam.fx == pytest.approx(full.calibration.camera.fx / 2)
    # one set of loader options for every log: camera options are accepted where there is no camera
    opts = {"image_mode": "gray", "image_reduce": 2, "decode_threads": 2}
    assert open_dataset(root, **opts).image(3).size == (376, 240)
    pcap = shared("velodyne_pcap", "rustlidarutils__velodyne_vlp16.pcap")
    assert len(list(open_dataset(pcap, **opts))) == len(list(open_dataset(pcap)))


def _zero_stamp_bag(path: Path, fmt: str) -> tuple[Path, np.ndarray, float]:
    """IMU, a cloud and a JPEG frame whose header stamps are all 0 (bag times are real)."""
    rng = np.random.default_rng(0)
    t_imu = T0 + np.arange(40) * 0.005
    scan = roadway_scan(T0 + 0.05, rng, 360)
    end = scan.stamp + float(scan.t_offset.max())
    with BagWriter(path, fmt) as w:
        T = w._T
        V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        for k, t in enumerate(t_imu):
            msg = T[IMU](header=w.header(0.0, "imu"), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
                         orientation_covariance=np.zeros(9), angular_velocity=V3(x=0.1 * k, y=0.0, z=0.0),
                         angular_velocity_covariance=np.zeros(9), linear_acceleration=V3(x=0.0, y=0.0, z=9.81),
                         linear_acceleration_covariance=np.zeros(9))
            w.write_msg("/imu", IMU, msg, float(t))
        from lvio.datasets.pointcloud2 import structured_cloud

        w.write_cloud("/points", 0.0, structured_cloud(scan), bag_time=end)
        fmt_, data = encode_compressed(np.full((16, 16), 90, np.uint8), "jpeg")
        w.write_msg("/cam", "sensor_msgs/msg/CompressedImage",
                    T["sensor_msgs/msg/CompressedImage"](header=w.header(0.0, "c"), format=fmt_, data=data), T0 + 0.1)
        return w.path, t_imu, scan.stamp


@pytest.mark.parametrize("fmt", FORMATS)
def test_zero_header_stamps_get_the_receive_time(tmp_path, fmt):
    path, t_imu, scan_stamp = _zero_stamp_bag(tmp_path / ("z.bag" if fmt == "bag" else "z"), fmt)
    ds = open_dataset(path)
    got = list(ds.read())
    imu = ImuBatch.concat([m for m in got if isinstance(m, ImuBatch)])
    np.testing.assert_allclose(imu.t, t_imu, atol=1e-9)
    np.testing.assert_allclose(imu.gyro[:, 0], 0.1 * np.arange(40))
    (scan,) = [m for m in got if isinstance(m, LidarScan)]
    assert scan.stamp == pytest.approx(scan_stamp, abs=1e-6)  # receive time - sweep duration = the sweep start
    (img,) = [m for m in got if isinstance(m, Image)]
    assert img.stamp == pytest.approx(T0 + 0.1, abs=1e-9)
    assert [m.stamp for m in got] == sorted(m.stamp for m in got)
    list(ds.read(end=T0 + 0.05))  # a second read of some of them counts nothing new
    st = ds.stats
    assert st.n_zero_stamps == 42 and st.zero_stamp_topics == {"/imu": 40, "/points": 1, "/cam": 1}
    assert ds.topics()["/imu"].notes["header_minus_bag_time_s"] == pytest.approx(0.0, abs=1e-6)
    assert ds.time_range[0] == pytest.approx(T0, abs=1e-6)
    r = subprocess.run([sys.executable, "-m", "lvio", "info", str(path), "--json"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr
    problems = json.loads(r.stdout)["problems"]
    assert any("header stamp 0" in p and "/imu" in p for p in problems)


@pytest.mark.parametrize("fmt", FORMATS)
def test_fast_imu_row_equals_the_deserializer(tmp_path, fmt):
    from rosbags.highlevel import AnyReader

    rng = np.random.default_rng(1)
    b = ImuBatch(T0 + np.arange(3) * 0.005, rng.normal(size=(3, 3)), rng.normal(size=(3, 3)))
    with BagWriter(tmp_path / ("i.bag" if fmt == "bag" else "i"), fmt) as w:
        for k in range(10):  # frame_id lengths 0..9: every CDR alignment case
            w.write_imu(b, topic=f"/imu{k}", frame_id="f" * k)
        path = w.path
    n = 0
    with AnyReader([path]) as r:
        for c, _, raw in r.messages():
            m = r.deserialize(raw, c.msgtype)
            want = (m.header.stamp.sec + m.header.stamp.nanosec * 1e-9, m.angular_velocity.x, m.angular_velocity.y,
                    m.angular_velocity.z, m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z)
            assert _imu_row(raw, fmt == "bag") == want
            assert _imu_row(bytes(raw) + b"\0" * 8, fmt == "bag") is None  # another layout: the generic path
            n += 1
    assert n == 30


@pytest.mark.parametrize("frac", [0.02, 0.25, 0.5, 0.75, 0.97])
def test_cut_db3_recovers_the_readable_prefix(tmp_path, frac):
    ms = []
    rng = np.random.default_rng(0)
    t = T0 + np.arange(400) / 200.0
    ms += [ImuBatch(t[i:i + 10], rng.normal(size=(10, 3)), rng.normal(size=(10, 3))) for i in range(0, 400, 10)]
    ms += [roadway_scan(T0 + 0.1 * k, rng, 360) for k in range(20)]
    ms.sort(key=lambda m: m.stamp)
    full = write_bag(tmp_path / "full", ms, fmt="db3")
    db3 = next(full.glob("*.db3"))
    cut = tmp_path / "cut"
    cut.mkdir()
    (cut / "metadata.yaml").write_text((full / "metadata.yaml").read_text())
    (cut / db3.name).write_bytes(db3.read_bytes()[: int(db3.stat().st_size * frac)])
    if frac < 0.05:  # cut before the first message page: one clear line, nothing to report
        from lvio.errors import DataError

        with pytest.raises(DataError, match="no complete message found.*420 of 420 messages"):
            open_dataset(cut)
        r = subprocess.run([sys.executable, "-m", "lvio", "info", str(cut)], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 1 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1
        return
    ds = open_dataset(cut)
    assert ds.stats.salvaged and "lost" in ds.stats.salvage_note and "stopped there" in ds.stats.salvage_note
    got = list(ds)
    imu = ImuBatch.concat([m for m in got if isinstance(m, ImuBatch)])
    assert 0 < len(imu) < len(t)
    np.testing.assert_allclose(imu.t, t[: len(imu)], atol=1e-9)  # a prefix of the log, nothing invented
    scans = [m for m in got if isinstance(m, LidarScan)]
    assert all(len(s) == 16 * 360 for s in scans) and [m.stamp for m in got] == sorted(m.stamp for m in got)
    n_total = 400 + 20
    lost = int(ds.stats.salvage_note.split(" of ")[0].rsplit("; ", 1)[-1])
    assert lost == n_total - len(ds._reader._index) and ds._reader._index  # counted against metadata.yaml
    assert ds.topics()["/imu/data"].count == len(imu)
    r = subprocess.run([sys.executable, "-m", "lvio", "info", str(cut)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr + r.stdout
    err = [line for line in r.stderr.splitlines() if "error" in line]
    assert len(err) == 1 and str(cut) in err[0] and "damaged" in err[0] and "lost" in err[0]
    assert "/imu/data" in r.stdout


def test_rosbag_module_keeps_its_public_names():
    import lvio.datasets.rosbag as rb
    from lvio.datasets import db3_recovery, mcap_recovery, ros1_recovery, ros_types

    for name in rb.__all__:
        assert hasattr(rb, name), name
    assert rb.Ros1Salvage is ros1_recovery.Ros1Salvage and rb.McapSalvage is mcap_recovery.McapSalvage
    assert rb.Db3Salvage is db3_recovery.Db3Salvage and rb.register_velodyne is ros_types.register_velodyne
    assert callable(rb._open_reader) and rb.BagStats().n_zero_stamps == 0  # trajectory_bag imports these


@pytest.mark.parametrize("fmt", ["bag", "mcap"])
def test_zero_packet_stamps_are_placed_by_the_packet_clock(tmp_path, fmt):
    from lvio.datasets.velodyne import Vlp16Decoder
    from test_velodyne import spinning_stream

    stream = spinning_stream(300, az0=9000, stamp0=T0)
    with BagWriter(tmp_path / ("v.bag" if fmt == "bag" else "v"), fmt) as w:
        P, S = w._T["velodyne_msgs/msg/VelodynePacket"], w._T["velodyne_msgs/msg/VelodyneScan"]
        for i in range(0, len(stream), 76):
            part = stream[i:i + 76]
            pk = [P(stamp=w._time(0.0), data=np.frombuffer(d, np.uint8)) for d, _ in part]
            w.write_msg("/velodyne_packets", "velodyne_msgs/msg/VelodyneScan",
                        S(header=w.header(0.0, "velodyne"), packets=pk), part[-1][1])  # received with its last packet
        path = w.path
    ds = open_dataset(path)
    got = list(ds.read())
    dec = Vlp16Decoder()
    ref = dec.add_packets([d for d, _ in stream], [t for _, t in stream]) + dec.flush()
    assert len(got) == len(ref) == 5
    for a, b in zip(got, ref, strict=True):
        assert a.stamp == pytest.approx(b.stamp, abs=1e-6)
        np.testing.assert_array_equal(a.xyz, b.xyz)
    assert ds.stats.zero_stamp_topics == {"/velodyne_packets": 4}  # one count per message


def test_stalled_motor_in_velodyne_scan_messages_is_counted(tmp_path):
    from test_velodyne import stalled_stream

    stream = stalled_stream(113, 754, 113, stamp0=T0)
    with BagWriter(tmp_path / "stall.bag") as w:
        for i in range(0, len(stream), 76):
            w.write_velodyne_scan("/velodyne_packets", [(t, d) for d, t in stream[i:i + 76]])
        path = w.path
    ds = open_dataset(path)
    scans = list(ds.read())
    assert sum(bool(s.meta["capped"]) for s in scans) == ds.stats.n_capped_sweeps == 3
    r = subprocess.run([sys.executable, "-m", "lvio", "info", str(path), "--check", "--json"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and any("3 sweep(s) read were closed" in p for p in json.loads(r.stdout)["problems"])
    list(ds.read())  # read again: the same sweeps are not counted twice
    assert ds.stats.n_capped_sweeps == 3
