"""Bag writer + loaders round trip: ROS1 .bag, ROS2 sqlite3 and mcap.

Clouds in each driver's time-field convention (with/without ring, NaNs), IMU, raw and
compressed images, VelodyneScan packets; values, units, ordering, counts and seeking.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from lvio.datasets.bag_writer import BagWriter, write_bag
from lvio.datasets.base import Dataset
from lvio.datasets.images import decode_compressed_image, decode_raw_image
from lvio.datasets.open import open_dataset
from lvio.datasets.pointcloud2 import infer_time_offsets, rings_from_elevation, structured_cloud
from lvio.datasets.rosbag import BagTopics, RosbagDataset
from lvio.tools.bench_io import roadway_scan

from lvio.errors import ConfigError, DataError
from lvio.records import Image, ImuBatch, LidarScan

FORMATS = ["bag", "db3", "mcap"]
T0 = 1_700_000_000.0  # epoch-like stamps, as real bags have
SWEEP = 0.1


def _vlp16_points(n_az: int = 360, seed: int = 0):
    rng = np.random.default_rng(seed)
    scan = roadway_scan(T0, rng, n_az)
    return scan.xyz, scan.ring.astype(np.uint16), (scan.t_offset / scan.t_offset.max() * 0.0995).astype(np.float64)


def _struct(fields: list[tuple[str, str, int]], itemsize: int, n: int) -> np.ndarray:
    names, formats, offsets = zip(*fields, strict=True)
    return np.zeros(n, dtype=np.dtype({"names": list(names), "formats": list(formats), "offsets": list(offsets),
                                       "itemsize": itemsize}))


def _conventions():
    """topic -> (structured cloud, header stamp, expected stamp, expected offsets, ring, unit, ring source)."""
    xyz, ring, rel = _vlp16_points()
    n = len(xyz)
    out = {}

    def base(fields, itemsize):
        a = _struct([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)] + fields, itemsize, n)
        a["x"], a["y"], a["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        return a

    a = base([("intensity", "<f4", 12), ("ring", "<u2", 16), ("time", "<f4", 18)], 22)
    a["ring"], a["time"] = ring, rel
    out["/velodyne"] = (a, T0, T0, rel, ring, "s", "field")
    a = base([("intensity", "<f4", 16), ("ring", "<u2", 20), ("time", "<f4", 24)], 32)  # PCL-padded, stamp = end
    a["ring"], a["time"] = ring, rel - rel.max()
    out["/velodyne_end"] = (a, T0 + rel.max(), T0, rel, ring, "s", "field")
    a = base([("intensity", "<f4", 16), ("t", "<u4", 20), ("reflectivity", "<u2", 24), ("ring", "<u1", 26),
              ("ambient", "<u2", 28), ("range", "<u4", 32)], 48)  # Ouster os_point
    a["t"], a["ring"] = np.round(rel * 1e9).astype(np.uint32), ring
    out["/ouster"] = (a, T0, T0, rel, ring, "ns", "field")
    a = base([("intensity", "<f4", 16), ("timestamp", "<f8", 24), ("ring", "<u2", 32)], 40)  # Hesai absolute
    a["timestamp"], a["ring"] = T0 + rel, ring
    out["/hesai"] = (a, T0, T0, rel, ring, "s", "field")
    a = base([("reflectivity", "<u1", 12), ("tag", "<u1", 13), ("line", "<u1", 14), ("offset_time", "<u4", 15)], 19)
    a["offset_time"], a["line"] = np.round(rel * 1e9).astype(np.uint32), ring  # Livox CustomPoint-like
    out["/livox"] = (a, T0, T0, rel, ring, "ns", "field")
    a = base([("intensity", "<f4", 12), ("time_offset", "<u4", 16)], 20)  # microseconds, unit must be inferred
    a["time_offset"] = np.round(rel * 1e6).astype(np.uint32)
    out["/micros_no_ring"] = (a, T0, T0, rel, ring, "us", "elevation")
    a = base([("intensity", "<f4", 12)], 16)  # no time, no ring
    out["/plain"] = (a, T0, T0, None, ring, "none", "elevation")
    return out


def _write_conventions(path, fmt):
    conv = _conventions()
    with BagWriter(path, fmt) as w:
        for topic, (arr, hstamp, *_rest) in conv.items():
            bad = arr.copy()
            bad["x"][:5] = np.nan
            bad["y"][5:7] = np.inf
            bad["x"][7:10], bad["y"][7:10], bad["z"][7:10] = 0, 0, 0
            w.write_cloud(topic, hstamp, bad, bag_time=hstamp + 0.1)
        path = w.path
    return path, conv


@pytest.mark.parametrize("fmt", FORMATS)
def test_cloud_conventions_roundtrip(tmp_path, fmt):
    path, conv = _write_conventions(tmp_path / "clouds", fmt)
    for topic, (arr, _h, stamp, rel, ring, unit, ring_src) in conv.items():
        ds = open_dataset(path, BagTopics(lidar=topic))
        scans = list(ds.read())
        assert len(scans) == 1 and isinstance(scans[0], LidarScan), topic
        s = scans[0]
        assert s.meta["n_raw"] == len(arr) and s.meta["n_invalid"] == 10, topic
        keep = np.ones(len(arr), bool)
        keep[:10] = False
        np.testing.assert_array_equal(s.xyz[:, 0], arr["x"][keep])
        assert s.meta["time_unit"] == unit, topic
        assert s.stamp == pytest.approx(stamp, abs=2e-6), topic
        if rel is None:
            assert s.t_offset is None
        else:
            assert s.t_offset.dtype == np.float32 and s.t_offset.min() >= 0
            np.testing.assert_allclose(s.t_offset, rel[keep], atol=2e-6, err_msg=topic)
        assert s.meta["ring_source"] == ring_src, topic
        np.testing.assert_array_equal(s.ring, ring[keep].astype(np.int16), err_msg=topic)


def test_time_unit_validation():
    rel = np.linspace(0, 0.1, 1000)
    assert infer_time_offsets((rel * 1e3).astype(np.float32), "time", T0).unit == "ms"  # not the driver's s
    bad = infer_time_offsets(np.linspace(0, 5.0, 100), "time", T0)  # 5 s is no sweep in any unit
    assert bad.t_offset is None and bad.unit == "none" and "fits no unit" in bad.note
    f32 = infer_time_offsets((T0 + rel).astype(np.float32), "timestamp", T0)  # absolute float32: 128 s steps
    assert f32.t_offset is None and "float32" in f32.note


def test_ring_reconstruction_vlp16_and_non_spinning():
    scan = roadway_scan(0.0, np.random.default_rng(1), 1800)
    ring, centres = rings_from_elevation(scan.xyz)
    np.testing.assert_array_equal(ring, scan.ring)
    np.testing.assert_allclose(centres, np.linspace(-15, 15, 16), atol=0.1)
    rng = np.random.default_rng(2)  # a solid-state-like cloud: elevations spread continuously
    pts = rng.uniform(-10, 10, (20000, 3)).astype(np.float32)
    assert rings_from_elevation(pts)[0] is None


def _image_set(rng):
    bgr = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    mosaic = rng.integers(0, 255, (24, 32), dtype=np.uint8)
    return {
        "mono8": Image(T0 + 0.0, rng.integers(0, 255, (24, 32), dtype=np.uint8), "mono8"),
        "bgr8": Image(T0 + 0.1, bgr, "bgr8"),
        "rgb8": Image(T0 + 0.2, bgr[..., ::-1].copy(), "rgb8"),
        "mono16": Image(T0 + 0.3, rng.integers(0, 65535, (24, 32), dtype=np.uint16), "mono16"),
        "bayer_rggb8": Image(T0 + 0.4, mosaic, "bayer_rggb8"),
    }


@pytest.mark.parametrize("fmt", FORMATS)
def test_raw_and_compressed_images(tmp_path, fmt):
    imgs = _image_set(np.random.default_rng(3))
    raw = write_bag(tmp_path / "raw", list(imgs.values()), fmt=fmt, image_format="raw")
    got = list(open_dataset(raw).read())
    assert [g.stamp for g in got] == pytest.approx([i.stamp for i in imgs.values()], abs=1e-9)
    for (enc, src), g in zip(imgs.items(), got, strict=True):
        if enc in ("mono8", "bgr8", "mono16"):
            assert g.encoding == enc and g.array.dtype == src.array.dtype
            np.testing.assert_array_equal(g.array, src.array)
        elif enc == "rgb8":
            assert g.encoding == "bgr8"
            np.testing.assert_array_equal(g.array, src.array[..., ::-1])
        else:
            np.testing.assert_array_equal(g.array, cv2.cvtColor(src.array, cv2.COLOR_BayerBG2BGR))
        assert g.array.flags.writeable
    png = write_bag(tmp_path / "png", [imgs["bgr8"], imgs["mono16"]], fmt=fmt, image_format="png")
    a, b = open_dataset(png).read()
    np.testing.assert_array_equal(a.array, imgs["bgr8"].array)
    np.testing.assert_array_equal(b.array, imgs["mono16"].array)
    assert b.encoding == "mono16"
    y, x = np.mgrid[0:48, 0:64]
    smooth = np.stack([x * 3, y * 4, x + y], -1).astype(np.uint8)
    jpg = write_bag(tmp_path / "jpg", [Image(T0, smooth, "bgr8")], fmt=fmt, jpeg_quality=95)
    (j,) = open_dataset(jpg).read()
    assert j.encoding == "bgr8" and np.abs(j.array.astype(int) - smooth).mean() < 2.0


def test_image_decode_errors():
    from rosbags.typesys import Stores, get_typestore

    T = get_typestore(Stores.ROS2_HUMBLE).types
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="c")
    msg = T["sensor_msgs/msg/Image"](header=hdr, height=4, width=4, encoding="yuv422_weird", is_bigendian=0,
                                     step=4, data=np.zeros(16, np.uint8))
    with pytest.raises(DataError, match="unsupported image encoding"):
        decode_raw_image(msg)
    short = T["sensor_msgs/msg/Image"](header=hdr, height=4, width=4, encoding="bgr8", is_bigendian=0,
                                       step=12, data=np.zeros(20, np.uint8))
    with pytest.raises(DataError, match="truncated"):
        decode_raw_image(short)
    big = T["sensor_msgs/msg/Image"](header=hdr, height=1, width=2, encoding="mono16", is_bigendian=1, step=4,
                                     data=np.array([1, 2, 0, 255], np.uint8))
    np.testing.assert_array_equal(decode_raw_image(big).array, [[258, 255]])
    junk = T["sensor_msgs/msg/CompressedImage"](header=hdr, format="jpeg", data=np.arange(50, dtype=np.uint8))
    with pytest.raises(DataError, match="could not decode"):
        decode_compressed_image(junk)


def _log(seconds=3.0, seed=0, n_az=360):
    """IMU 200 Hz, LiDAR 10 Hz (PointCloud2, bag time at sweep end), camera 20 Hz, time-ordered."""
    rng = np.random.default_rng(seed)
    t_imu = T0 + np.arange(int(seconds * 200)) / 200.0
    gyro = rng.normal(0, 0.1, (len(t_imu), 3))
    acc = rng.normal(0, 0.1, (len(t_imu), 3)) + [0, 0, 9.81]
    out = [ImuBatch(t_imu[i:i + 10], gyro[i:i + 10], acc[i:i + 10]) for i in range(0, len(t_imu), 10)]
    for k in range(int(seconds * 10)):
        out.append(roadway_scan(T0 + 0.1 * k + 0.003, rng, n_az))
    for k in range(int(seconds * 20)):
        out.append(Image(T0 + 0.05 * k + 0.001, rng.integers(0, 255, (12, 16), dtype=np.uint8), "mono8"))
    out.sort(key=lambda m: m.stamp)
    return out, (t_imu, gyro, acc)


@pytest.mark.parametrize("fmt", FORMATS)
def test_full_roundtrip_order_counts_seek(tmp_path, fmt):
    log, (t_imu, gyro, acc) = _log()
    path = write_bag(tmp_path / "log", iter(log), fmt=fmt, image_format="png")
    ds = open_dataset(path)
    assert isinstance(ds, Dataset) and ds.sensors == {"imu", "lidar", "camera"}
    info = ds.topics()
    assert {i.kind: i.count for i in info.values()} == {"imu": 600, "lidar": 30, "camera": 60}
    assert ds.time_range == pytest.approx((T0, t_imu[-1]), abs=1e-6)
    allm = list(ds)
    stamps = [m.stamp for m in allm]
    assert stamps == sorted(stamps)
    imu = ImuBatch.concat([m for m in allm if isinstance(m, ImuBatch)])
    np.testing.assert_allclose(imu.t, t_imu, atol=1e-9)
    np.testing.assert_array_equal(imu.gyro, gyro)
    np.testing.assert_array_equal(imu.accel, acc)
    scans = [m for m in allm if isinstance(m, LidarScan)]
    src = [m for m in log if isinstance(m, LidarScan)]
    assert len(scans) == 30 and ds.stats.n_late_dropped == 0
    np.testing.assert_array_equal(scans[7].xyz, src[7].xyz)
    np.testing.assert_array_equal(scans[7].ring, src[7].ring)
    np.testing.assert_allclose(scans[7].t_offset, src[7].t_offset, atol=1e-7)
    assert scans[7].stamp == pytest.approx(src[7].stamp, abs=1e-6)
    # Seeking: the same measurements as filtering the full stream, and the index is used.
    s0, s1 = T0 + 2.02, T0 + 2.5
    n_before = ds.stats.n_messages
    part = list(ds.read(start=s0, end=s1))
    read_msgs = ds.stats.n_messages - n_before
    want = [m for m in allm if not isinstance(m, ImuBatch) and s0 <= m.stamp < s1]
    assert [m.stamp for m in part if not isinstance(m, ImuBatch)] == [m.stamp for m in want]
    got_imu = ImuBatch.concat([m for m in part if isinstance(m, ImuBatch)])
    np.testing.assert_allclose(got_imu.t, t_imu[(t_imu >= s0) & (t_imu < s1)], atol=1e-9)
    assert part[0].stamp >= s0
    assert read_msgs < 0.8 * ds.stats.n_messages / 2  # far fewer messages than a full pass
    only = list(ds.read(start=s0, kinds=["lidar"]))
    assert all(isinstance(m, LidarScan) for m in only) and len(only) == 9  # k = 21..29


def test_topic_selection_and_errors(tmp_path):
    rng = np.random.default_rng(0)
    with BagWriter(tmp_path / "two.bag") as w:
        for k in range(5):
            b = ImuBatch(T0 + k * 0.01 + np.zeros(1), rng.normal(size=(1, 3)), rng.normal(size=(1, 3)))
            w.write_imu(b, "/imu/a")
        for k in range(3):
            b = ImuBatch(T0 + k * 0.01 + np.zeros(1), rng.normal(size=(1, 3)), rng.normal(size=(1, 3)))
            w.write_imu(b, "/imu/b")
        path = w.path
    assert RosbagDataset(path).stream_topic("imu") == "/imu/a"  # most messages wins
    assert RosbagDataset(path, BagTopics.parse("imu=/imu/b")).topics()["/imu/b"].count == 3
    with pytest.raises(ConfigError, match="not in the bag"):
        RosbagDataset(path, BagTopics(imu="/nope"))
    with pytest.raises(ConfigError, match="not a lidar"):
        RosbagDataset(path, BagTopics(lidar="/imu/a"))
    with pytest.raises(ConfigError):
        BagTopics.parse("gps=/fix")


def test_open_dataset_dispatch(tmp_path, shared):
    with pytest.raises(DataError, match="unsupported log") as exc:
        open_dataset(tmp_path)
    assert str(tmp_path) in exc.value.line() and "EuRoC" in exc.value.line()
    with pytest.raises(DataError, match="does not exist"):
        open_dataset(tmp_path / "missing.bag")
    log, _ = _log(1.0)
    d = write_bag(tmp_path / "r2", iter(log), fmt="db3", image_format="png")
    db3 = next(d.glob("*.db3"))
    assert isinstance(open_dataset(db3), RosbagDataset)
    assert open_dataset(shared("euroc_v101_micro")).sensors == {"imu", "camera"}


def _pcap_packets(path):
    """(stamp, 1206-byte payload) of each VLP-16 data packet in a classic libpcap file (Ethernet/IPv4/UDP)."""
    data = path.read_bytes()
    magic = struct.unpack("<I", data[:4])[0]
    bo = "<" if magic in (0xA1B2C3D4, 0xA1B23C4D) else ">"
    nano = magic in (0xA1B23C4D, 0x4D3CB2A1)
    pos, out = 24, []
    while pos + 16 <= len(data):
        sec, frac, incl, _ = struct.unpack(bo + "IIII", data[pos:pos + 16])
        frame = data[pos + 16: pos + 16 + incl]
        pos += 16 + incl
        if len(frame) >= 42 + 1206 and frame[12:14] == b"\x08\x00":
            ihl = (frame[14] & 0x0F) * 4
            payload = frame[14 + ihl + 8:]
            if len(payload) == 1206:
                out.append((sec + frac * (1e-9 if nano else 1e-6), payload))
    return out


@pytest.mark.parametrize("fmt", ["bag", "mcap"])
def test_velodyne_scan_packets_roundtrip(tmp_path, shared, fmt):
    velodyne = pytest.importorskip("lvio.datasets.velodyne")
    packets = _pcap_packets(shared("velodyne_pcap", "mrpt__sample_velodyne_vlp16_gps.pcap"))
    assert len(packets) > 200
    with BagWriter(tmp_path / "vel", fmt) as w:
        for i in range(0, len(packets), 76):  # ~one revolution per VelodyneScan, as the driver publishes
            w.write_velodyne_scan("/velodyne_packets", packets[i:i + 76])
        path = w.path
    ds = open_dataset(path)
    assert ds.topics()["/velodyne_packets"].msgtype == "velodyne_msgs/msg/VelodyneScan"
    scans = list(ds.read())
    dec = velodyne.Vlp16Decoder(return_mode="strongest")
    ref = []
    for t, p in packets:
        ref += dec.add_packet(p, t)
    ref += dec.flush()
    assert len(scans) == len(ref) >= 3
    for a, b in zip(scans, ref, strict=True):
        assert a.stamp == pytest.approx(b.stamp, abs=1e-6) and len(a) == len(b)
        np.testing.assert_array_equal(a.xyz, b.xyz)
        assert a.topic == "/velodyne_packets"


def test_sensor_clock_mismatch_is_reported(tmp_path):
    scan = roadway_scan(5.0, np.random.default_rng(0), 90)  # LiDAR stamped in its own clock (s since power-on)
    with BagWriter(tmp_path / "clk.bag") as w:
        w.write_imu(ImuBatch(T0 + np.arange(3) * 0.005, np.zeros((3, 3)), np.zeros((3, 3))))
        w.write_cloud("/velodyne_points", scan.stamp, structured_cloud(scan), bag_time=T0 + 0.01)
        path = w.path
    ds = open_dataset(path)
    assert ds.clock_spread_s > 1e9 and "different clocks" in ds.stats.warnings[0]
    assert ds.stats.n_corrupt == 0 and len(list(ds.read())) == 2


@pytest.mark.parametrize("fmt, compression", [("bag", "lz4"), ("bag", "bz2"), ("bag", "none"), ("mcap", "zstd"),
                                               ("mcap", "none"), ("db3", "zstd")])
def test_compressed_bags_and_salvage(tmp_path, fmt, compression):
    log, (t_imu, _, _) = _log(2.0)
    with BagWriter(tmp_path / "z", fmt, compression=compression) as w:
        for m in log:
            if isinstance(m, ImuBatch):
                w.write_imu(m)
            elif isinstance(m, LidarScan):
                w.write_scan(m)
            else:
                w.write_image(m, "/cam", image_format="raw")
        path = w.path
    full = list(open_dataset(path))
    assert sum(len(m) for m in full if isinstance(m, ImuBatch)) == len(t_imu)
    # cut inside the data: the index / database is unreadable, complete records are recovered
    if fmt == "bag":
        cut = tmp_path / "cut.bag"
        cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.6)])
    else:
        cut = tmp_path / "cut"
        cut.mkdir()
        (cut / "metadata.yaml").write_text((path / "metadata.yaml").read_text())
        f = next(path.glob(f"*.{fmt}"))
        (cut / f.name).write_bytes(f.read_bytes()[: int(f.stat().st_size * 0.6)])
    ds = open_dataset(cut)
    assert ds.stats.salvaged
    got = list(ds)
    n_imu = sum(len(m) for m in got if isinstance(m, ImuBatch))
    assert 0 < n_imu < len(t_imu)
    assert [m.stamp for m in got] == sorted(m.stamp for m in got)
    imu = ImuBatch.concat([m for m in got if isinstance(m, ImuBatch)])
    np.testing.assert_allclose(imu.t, t_imu[:n_imu], atol=1e-9)  # a prefix, nothing invented


@pytest.mark.parametrize("threads", [0, 2])
def test_corrupt_jpeg_is_counted_not_raised(tmp_path, threads):
    with BagWriter(tmp_path / "j.bag") as w:
        w.write_image(Image(T0, np.full((8, 8), 7, np.uint8), "mono8"), "/cam")
        msg = w._T["sensor_msgs/msg/CompressedImage"](header=w.header(T0 + 0.1, "c"), format="jpeg",
                                                      data=np.arange(64, dtype=np.uint8))
        w.write_msg("/cam", "sensor_msgs/msg/CompressedImage", msg, T0 + 0.1)
        w.write_image(Image(T0 + 0.2, np.full((8, 8), 9, np.uint8), "mono8"), "/cam")
        path = w.path
    ds = RosbagDataset(path, decode_threads=threads)
    got = list(ds)
    assert [g.stamp for g in got] == pytest.approx([T0, T0 + 0.2]) and ds.stats.n_corrupt == 1


def test_bench_io_log_is_the_papers_rig():
    from lvio.tools.bench_io import synth_measurements

    ms = list(synth_measurements(0.5, seed=0, width=1280, height=720))
    scans = [m for m in ms if isinstance(m, LidarScan)]
    imgs = [m for m in ms if isinstance(m, Image)]
    imu = ImuBatch.concat([m for m in ms if isinstance(m, ImuBatch)])
    assert len(scans) == 5 and len(scans[0]) == 28_800 and set(np.unique(scans[0].ring)) == set(range(16))
    assert 0.099 < scans[0].duration < 0.1 and len(imgs) == 15 and imgs[0].size == (1280, 720)
    assert len(imu) == 100 and np.allclose(np.diff(imu.t), 0.005)
    assert [m.stamp for m in ms] == sorted(m.stamp for m in ms)


def test_rgb_and_bayer_go_into_jpeg_as_bgr(tmp_path):
    y, x = np.mgrid[0:32, 0:48]
    bgr = np.stack([x * 5, y * 7, x + y + 40], -1).astype(np.uint8)
    path = write_bag(tmp_path / "c", [Image(T0, bgr[..., ::-1].copy(), "rgb8")], fmt="mcap", image_format="png")
    (img,) = open_dataset(path).read()
    np.testing.assert_array_equal(img.array, bgr)
