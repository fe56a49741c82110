"""The fast read path of ROS1 bags: zero-copy messages from the index, and the PointCloud2 / time
field shortcuts, checked against rosbags' own reader and straightforward reference code."""

from __future__ import annotations

import mmap
from types import SimpleNamespace as NS

import numpy as np
import pytest
from lvio.datasets.bag_writer import BagWriter
from lvio.datasets.pointcloud2 import decode_pointcloud2, infer_time_offsets, structured_cloud
from lvio.datasets.ros1_chunks import Ros1IndexedMessages
from lvio.datasets.rosbag import RosbagDataset
from lvio.tools.bench_io import roadway_scan

from lvio.records import Image, ImuBatch, LidarScan

T0 = 1_700_000_000.0


def _bag(path, compression):
    """Several chunks (a 28.8k-point scan is ~630 KB), a topic that first appears mid-log."""
    rng = np.random.default_rng(3)
    with BagWriter(path, "bag", compression=compression) as w:
        for k in range(4):
            t = T0 + 0.1 * k
            w.write_imu(ImuBatch(t + np.arange(20) * 0.005, rng.normal(size=(20, 3)), rng.normal(size=(20, 3))))
            w.write_scan(roadway_scan(t, rng))
            if k >= 1:
                img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
                w.write_image(Image(t + 0.05, img, "bgr8"), "/cam")
        return w.path


@pytest.mark.parametrize("compression", ["none", "lz4", "bz2"])
def test_indexed_messages_equal_rosbags_reader(tmp_path, compression):
    ds = RosbagDataset(_bag(tmp_path / "b.bag", compression))
    fast, reader = ds._source, ds._reader
    assert isinstance(fast, Ros1IndexedMessages)
    conns = reader.connections
    t_mid = (reader.start_time + reader.end_time) // 2
    for sel, start, stop in [(conns, None, None), (conns[::-1], None, None), (conns[1:], t_mid, None),
                             (conns, reader.start_time + 7_000_000, t_mid), (conns, reader.end_time, None)]:
        want = [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages(sel, start=start, stop=stop)]
        got = [(c.topic, t, bytes(raw)) for c, t, raw in fast.messages(sel, start=start, stop=stop)]
        assert got == want
    assert len(want) == 0 and len(list(fast.messages(conns))) == 4 * 20 + 4 + 3
    if compression == "none":  # payloads are slices of the mapped file, not copies
        raw = next(iter(fast.messages(conns)))[2]
        assert isinstance(raw, memoryview) and isinstance(raw.obj, mmap.mmap)
    ds.close()


def test_equal_receive_times_keep_rosbags_order(tmp_path):
    """Messages of several connections at one receive time come in the order the connections are
    asked in (rosbags merges its per-connection indexes comparing times only), not in file order."""
    with BagWriter(tmp_path / "tie", "bag") as w:
        for k in range(6):
            for topic in (["/b", "/a", "/c"] if k % 2 else ["/c", "/a", "/b"]):
                w.write_raw(topic, "std_msgs/msg/String", bytes([4, 0, 0, 0]) + f"{topic}{k}".encode()[:4], T0 + k)
        path = w.path
    ds = RosbagDataset(path)
    conns = sorted(ds._reader.connections, key=lambda c: c.topic)
    for sel in (conns, conns[::-1], conns[1:]):
        want = [(c.topic, t, bytes(raw)) for c, t, raw in ds._reader.messages(sel)]
        got = [(c.topic, t, bytes(raw)) for c, t, raw in ds._source.messages(sel)]
        assert got == want and len({t for _, t, _ in got}) == 6
    assert [c.topic for c, _, _ in ds._source.messages(conns)][:6] == ["/a", "/b", "/c"] * 2
    ds.close()


@pytest.mark.parametrize("compression", ["none", "lz4", "bz2"])
def test_damaged_chunk_behind_intact_index_loses_only_its_messages(tmp_path, compression):
    """Bytes overwritten inside a chunk while the index at the end still reads: uncompressed, the
    one message whose record header is hit is lost; compressed, the chunk's messages are. Each is
    counted with a line naming what is wrong; every other message still comes, in order."""
    path = _bag(tmp_path / "b.bag", compression)
    full = RosbagDataset(path)
    index = full._reader.readers[0].indexes
    before = [(c.topic, t) for c, t, _ in full._source.messages(full._reader.connections)]
    pos = sorted(full._reader.readers[0].chunks)[1]
    c = full._reader.readers[0].chunks[pos]
    in_chunk = sorted((e.offset, e.time, cid) for cid, ix in index.items() for e in ix if e.chunk_pos == pos)
    topic = {x.id: x.topic for x in full._reader.connections}
    if compression == "none":  # the record header of the chunk's first indexed message
        at, lost = c.datapos + in_chunk[0][0], {(topic[in_chunk[0][2]], in_chunk[0][1])}
    else:  # the compressed stream's header
        at, lost = c.datapos, {(topic[cid], t) for _, t, cid in in_chunk}
    full.close()
    data = bytearray(path.read_bytes())
    data[at:at + 16] = b"\xff" * 16
    path.write_bytes(bytes(data))

    ds = RosbagDataset(path)
    assert not ds.stats.salvaged and ds._source is not ds._reader
    got = [(c.topic, t) for c, t, _ in ds._messages(ds._reader.connections)]
    assert got == [m for m in before if m not in lost]
    assert ds.stats.n_corrupt == len(lost)
    why = "past the chunk's end" if compression == "none" else f"chunk at byte {pos} unreadable"
    assert all("unreadable message" in e and why in e for e in ds.stats.errors)
    assert any(isinstance(m, Image) for m in ds.read())  # the frame in the last chunk is still read
    assert ds.stats.n_corrupt == len(lost)  # the probes at open, this pass and read(): each message once
    ds.close()


def test_unexpected_index_layout_falls_back_to_rosbags(tmp_path, monkeypatch):
    from lvio.datasets import ros1_chunks

    path = _bag(tmp_path / "b.bag", "none")
    want = [m.stamp for m in RosbagDataset(path).read()]
    monkeypatch.setattr(ros1_chunks.Ros1IndexedMessages, "_entries", lambda self, cid: np.zeros((1, 2), np.int64))
    ds = RosbagDataset(path)
    assert ds._source is ds._reader and [m.stamp for m in ds.read()] == want
    ds.close()


def test_read_through_index_equals_rosbags_path(tmp_path):
    path = _bag(tmp_path / "b.bag", "none")
    a, b = RosbagDataset(path, image_mode="gray"), RosbagDataset(path, image_mode="gray")
    b._source = b._reader  # rosbags' own message reading
    for kw in ({}, {"start": T0 + 0.12, "end": T0 + 0.31}):
        ma, mb = list(a.read(**kw)), list(b.read(**kw))
        assert [type(m) for m in ma] == [type(m) for m in mb] and [m.stamp for m in ma] == [m.stamp for m in mb]
        for x, y in zip(ma, mb, strict=True):
            if isinstance(x, LidarScan):
                assert np.array_equal(x.xyz, y.xyz) and np.array_equal(x.t_offset, y.t_offset)
            elif isinstance(x, Image):
                assert np.array_equal(x.array, y.array)
            else:
                assert np.array_equal(x.accel, y.accel)
    a.close()
    b.close()


def _reference_offsets(values, scale, offset0):
    """The direct formula: float64 v * scale - offset0, shifted to start at 0 when negative, float32."""
    rel = values.astype(np.float64) * scale - offset0
    r0 = rel.min()
    return (rel - r0 if r0 < 0 else rel).astype(np.float32), min(r0, 0.0)


@pytest.mark.parametrize("case", ["f32_s", "f32_end", "u32_ns", "f64_abs", "u64_abs_ns", "f32_ms"])
def test_time_offsets_bit_exact_and_copied(case):
    rng = np.random.default_rng(7)
    rel = np.sort(rng.uniform(0, 0.1, 5000))
    values, field, scale, offset0 = {
        "f32_s": (rel.astype(np.float32), "time", 1.0, 0.0),
        "f32_end": ((rel - 0.1).astype(np.float32), "time", 1.0, 0.0),
        "u32_ns": (np.round(rel * 1e9).astype(np.uint32), "t", 1e-9, 0.0),
        "f64_abs": (T0 + rel, "timestamp", 1.0, T0),
        "u64_abs_ns": (np.round((T0 + rel) * 1e9).astype(np.uint64), "timestamp", 1e-9, T0),
        "f32_ms": ((rel * 1e3).astype(np.float32), "time", 1e-3, 0.0),
    }[case]
    want, shift = _reference_offsets(values, scale, offset0)
    got = infer_time_offsets(values, field, T0)
    assert got.stamp == T0 + shift
    np.testing.assert_array_equal(got.t_offset, want)
    assert not np.shares_memory(got.t_offset, values)


def test_cloud_validity_and_xyz_exact():
    rng = np.random.default_rng(5)
    scan = roadway_scan(T0, rng, 300)
    arr = structured_cloud(scan)
    arr["x"][:3] = [np.nan, np.inf, -np.inf]
    arr["z"][3] = np.nan
    arr["x"][4:6], arr["y"][4:6], arr["z"][4:6] = 0, 0, 0
    arr["x"][6], arr["y"][6], arr["z"][6] = 0, 0, 1e-40  # a subnormal is a return, not "no return"
    data = arr.view(np.uint8).reshape(-1)

    fields = [NS(name=n, offset=o, datatype=d, count=1) for n, o, d in
              [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("time", 18, 7)]]
    msg = NS(header=NS(stamp=NS(sec=int(T0), nanosec=0), frame_id="velodyne"), height=1, width=len(arr),
             point_step=22, row_step=22 * len(arr), is_bigendian=False, fields=fields, data=data)
    s = decode_pointcloud2(msg)
    keep = np.ones(len(arr), bool)
    keep[:6] = False
    assert s.meta["n_invalid"] == 6 and len(s) == keep.sum()
    np.testing.assert_array_equal(s.xyz, np.stack([arr["x"], arr["y"], arr["z"]], 1)[keep])
    np.testing.assert_array_equal(s.t_offset, arr["time"][keep])
    assert s.xyz.flags.c_contiguous and not np.shares_memory(s.xyz, data) and not np.shares_memory(s.t_offset, data)


def test_bench_cpu_budget_covers_every_stage(tmp_path):
    from lvio.datasets.bag_writer import write_bag
    from lvio.datasets.images import ImageDecode
    from lvio.tools.bench_io import cpu_budget, synth_measurements

    path = write_bag(tmp_path / "b.bag", synth_measurements(0.5, width=320, height=180), jpeg_quality=80)
    b = cpu_budget(path, ImageDecode("gray", 2))
    stages = ("read_messages", "imu_rows", "pointcloud2_deserialize", "pointcloud2_decode", "image_deserialize",
              "jpeg_decode")
    assert all(b[k] > 0 for k in stages) and b["jpeg_kb_per_frame"] > 1
    assert b["jpeg_ms_per_frame"] == pytest.approx(b["jpeg_decode"] * 0.5 / 15, rel=0.05)
