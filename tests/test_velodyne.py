"""VLP-16 packet decoding, sweep assembly and the pcap dataset: synthetic packets and real captures."""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import numpy as np
import pytest
from lvio.datasets.base import Dataset
from lvio.datasets.pcap import PcapDataset, scan_pcap
from lvio.datasets.velodyne import (
    ELEVATION_DEG,
    RING_OF_LASER,
    VERTICAL_OFFSET_M,
    Vlp16Decoder,
    decode_packet,
    decode_packets,
)

from lvio.errors import DataError

STEP = 40  # 0.4 deg per block (0.4 deg / 110.592 us = 602.8 rpm): one turn = 900 blocks = 75 packets
PACKET_US = 12 * 110.592
MRPT = ("velodyne_pcap", "mrpt__sample_velodyne_vlp16_gps.pcap")
RUST = ("velodyne_pcap", "rustlidarutils__velodyne_vlp16.pcap")


def make_packet(az_cdeg, dist_raw, refl=None, ts_us: int = 0, mode: int = 0x37, product: int = 0x22) -> bytes:
    """A VLP-16 data packet from (12,) block azimuths and (12, 32) raw distances (2 mm units)."""
    az = np.asarray(az_cdeg, np.uint16)
    dist = np.broadcast_to(np.asarray(dist_raw, np.uint16), (12, 32))
    refl = np.broadcast_to(np.asarray(100 if refl is None else refl, np.uint8), (12, 32))
    blocks = np.zeros((12, 100), np.uint8)
    blocks[:, 0], blocks[:, 1] = 0xFF, 0xEE
    blocks[:, 2], blocks[:, 3] = az & 0xFF, az >> 8
    ch = blocks[:, 4:].reshape(12, 32, 3)
    ch[..., 0], ch[..., 1], ch[..., 2] = dist & 0xFF, dist >> 8, refl
    return blocks.tobytes() + struct.pack("<IBB", ts_us % 3_600_000_000, mode, product)


def spinning_stream(n_packets: int, az0: int = 0, t0_us: float = 0.0, dist_raw=5000, stamp0: float = 100.0):
    """Packets of a sensor turning STEP per block from azimuth az0 (0.01 deg); (payload, stamp) list."""
    out = []
    for p in range(n_packets):
        az = (az0 + STEP * (12 * p + np.arange(12))) % 36000
        ts = t0_us + p * PACKET_US
        out.append((make_packet(az, dist_raw, ts_us=int(round(ts))), stamp0 + (ts - t0_us) * 1e-6))
    return out


def decode_all(stream, dec=None):
    dec = dec or Vlp16Decoder()
    scans = []
    for data, stamp in stream:
        scans += dec.add_packet(data, stamp)
    return scans + dec.flush(), dec


# -- one packet ---------------------------------------------------------------------------------

def test_decode_exact_xyz_rings_times():
    az = np.full(12, 9000)  # every block at 90 deg, no rotation: azimuths stay 90 deg
    az[0] = 0
    az[1] = 0  # block 0 -> gap 0 (next block also at 0): azimuth exactly 0 for its 32 points
    dist = np.tile(np.arange(1, 33, dtype=np.uint16) * 500, (12, 1))  # 1 m, 2 m, ... by channel
    pkt = decode_packet(make_packet(az, dist, ts_us=123456))
    assert len(pkt) == 384 and pkt.timestamp_us == 123456 and pkt.return_mode == "strongest"
    r = dist[0, :16] * 0.002
    w = np.deg2rad(ELEVATION_DEG)
    v = VERTICAL_OFFSET_M
    # block 0, first sequence: azimuth 0 -> along +x
    np.testing.assert_allclose(pkt.xyz[:16, 0], r * np.cos(w) - v * np.sin(w), atol=1e-5)
    np.testing.assert_allclose(pkt.xyz[:16, 1], 0.0, atol=1e-6)
    np.testing.assert_allclose(pkt.xyz[:16, 2], r * np.sin(w) + v * np.cos(w), atol=1e-5)
    # block 2 sits at 90 deg clockwise from above: pointing right, i.e. -y in the ROS frame
    b2 = slice(64, 80)
    np.testing.assert_allclose(pkt.xyz[b2, 1], -(r * np.cos(w) - v * np.sin(w)), atol=1e-5)
    np.testing.assert_allclose(pkt.xyz[b2, 0], 0.0, atol=1e-5)
    np.testing.assert_array_equal(pkt.ring[:16], [0, 8, 1, 9, 2, 10, 3, 11, 4, 12, 5, 13, 6, 14, 7, 15])
    np.testing.assert_array_equal(pkt.ring[:16], RING_OF_LASER)
    assert np.all(np.diff(ELEVATION_DEG[np.argsort(RING_OF_LASER)]) > 0)  # ring 0 lowest .. 15 highest
    # VLP-16 timing table: 110.592 us per block, 55.296 us per sequence, 2.304 us per laser
    b, h, laser = np.meshgrid(np.arange(12), np.arange(2), np.arange(16), indexing="ij")
    np.testing.assert_allclose(pkt.t_us, (110.592 * b + 55.296 * h + 2.304 * laser).ravel(), atol=1e-9)
    np.testing.assert_allclose(pkt.distance[:32], dist[0] * 0.002, rtol=1e-6)


def test_azimuth_interpolation_second_sequence_half_way():
    az = 1000 + STEP * np.arange(12)
    pkt = decode_packet(make_packet(az, 5000))
    a = pkt.azimuth.reshape(12, 2, 16)
    np.testing.assert_allclose(a[:, 0, 0], az / 100.0)  # laser 0 of sequence 1 = block azimuth
    np.testing.assert_allclose(a[:, 1, 0], az / 100.0 + 0.2)  # sequence 2 starts half way to the next block
    np.testing.assert_allclose(a[3, 1, 15], az[3] / 100.0 + 0.4 * (55.296 + 15 * 2.304) / 110.592)
    np.testing.assert_allclose(a[11] - a[10], 0.4)  # the last block reuses the previous gap
    np.testing.assert_allclose(pkt.seq_azimuth, a[:, :, 0].ravel())


def test_azimuth_gap_across_360():
    az = (35900 + STEP * np.arange(12)) % 36000  # 359 deg .. 3.4 deg inside one packet
    pkt = decode_packet(make_packet(az, 5000))
    a = pkt.azimuth.reshape(12, 2, 16)
    assert a[2, 0, 0] == pytest.approx(359.8)
    assert a[2, 1, 0] == pytest.approx(0.0, abs=1e-9)  # 359.8 + 0.2 wraps to 0
    np.testing.assert_allclose(a[3, 0, 0], 0.2)  # the gap over 360 -> 0 is still 0.4 deg
    np.testing.assert_allclose(a[1, 1, 15], 359.4 + 0.4 * (55.296 + 15 * 2.304) / 110.592)
    assert np.all((pkt.azimuth >= 0) & (pkt.azimuth < 360))


def test_dual_return_modes():
    az = np.repeat(2000 + 2 * STEP * np.arange(6), 2)  # block pairs share an azimuth
    dist = np.zeros((12, 32), np.uint16)
    refl = np.zeros((12, 32), np.uint8)
    dist[0::2], refl[0::2] = 4000, 50  # last return: 8 m, reflectivity 50
    dist[1::2], refl[1::2] = 1500, 200  # odd block: 3 m, brighter -> strongest
    dist[1::2, :8], refl[1::2, :8] = 1000, 20  # channels 0-7: dimmer -> a second-strongest return
    dist[1::2, 8:12], refl[1::2, 8:12] = 4000, 50  # channels 8-11: identical to the last return
    data = make_packet(az, dist, refl, mode=0x39)
    last = decode_packet(data, "last")
    assert last.return_mode == "dual" and len(last) == 6 * 32
    np.testing.assert_allclose(last.distance, 8.0)
    strong = decode_packet(data, "strongest")
    expect = np.where(refl[1::2] > refl[0::2], dist[1::2], dist[0::2]).ravel() * 0.002
    np.testing.assert_allclose(strong.distance, expect, rtol=1e-6)
    assert set(np.round(strong.distance, 3)) == {8.0, 3.0}
    both = decode_packet(data, "dual")
    assert len(both) == 6 * 32 * 2 - 6 * 4  # the 4 identical second returns per pair are dropped
    # dual packets: the pair shares one firing time, sequence s = 2 * pair + half
    assert np.isin(both.t_us[both.return_id == 1], last.t_us).all()
    np.testing.assert_allclose(last.t_us.reshape(6, 2, 16)[1, 0, 0], 110.592)
    np.testing.assert_allclose(last.azimuth.reshape(6, 2, 16)[0, 1, 0], 20.0 + 0.4)  # gap to the next pair


def test_packet_errors_name_the_packet():
    good = make_packet(np.arange(12) * STEP, 5000)
    dec = Vlp16Decoder()
    dec.add_packet(good, 0.0)
    with pytest.raises(DataError, match=r"1000 bytes.*#1"):
        dec.add_packet(good[:1000], 0.001)
    with pytest.raises(DataError, match=r"0x28 \(VLP-32C\).*#2"):
        dec.add_packet(good[:-1] + b"\x28", 0.002)
    bad_flag = b"\x00\x00" + good[2:]
    with pytest.raises(DataError, match="flag"):
        decode_packet(bad_flag)
    last_mode = good[:1204] + b"\x38\x22"
    with pytest.raises(DataError, match="return_mode='last'"):
        decode_packet(last_mode, "strongest")
    assert len(decode_packet(last_mode, "last")) == 384
    with pytest.raises(DataError, match="return_mode"):
        Vlp16Decoder(return_mode="first")  # type: ignore[arg-type]
    # early VLP-16 firmware says 0x21; an HDL-32E (same byte) has a ~2.4x smaller block step
    assert len(decode_packet(good[:-1] + b"\x21")) == 384
    hdl = make_packet(np.arange(12) * 16, 5000, product=0x21)
    with pytest.raises(DataError, match="0x21"):
        decode_packet(hdl)


def test_position_packets_skipped_and_range_filter():
    dist = np.full((12, 32), 5000, np.uint16)
    dist[:, 0] = 0  # no return
    dist[:, 1] = 100  # 0.2 m < min_range
    dist[:, 2] = 65535  # 131.07 m > max_range
    stream = spinning_stream(100, dist_raw=dist)
    dec = Vlp16Decoder()
    scans = []
    for i, (data, stamp) in enumerate(stream):
        if i % 10 == 0:
            assert dec.add_packet(bytes(512), stamp) == []
        scans += dec.add_packet(data, stamp)
    scans += dec.flush()
    assert dec.stats.n_position_packets == 10 and dec.stats.n_packets == 100
    n_fire = 100 * 12  # channel 0 / 16 is laser 0 of each sequence; 1, 2 -> lasers 1, 2 of seq 1
    assert dec.stats.n_dropped_zero == n_fire and dec.stats.n_dropped_range == 2 * n_fire
    assert sum(len(s) for s in scans) == 100 * 384 - 3 * n_fire
    d = np.concatenate([np.linalg.norm(s.xyz, axis=1) for s in scans])
    assert d.min() > 9.9 and d.max() < 10.1


# -- sweeps -------------------------------------------------------------------------------------

def test_sweeps_split_at_azimuth_wrap():
    stream = spinning_stream(200, az0=30000)  # starts at 300 deg: 2.5 turns of 75.4 packets
    scans, dec = decode_all(stream)
    assert [s.meta["partial"] for s in scans] == [True, False, False, True]
    first, full = scans[0], scans[1:3]
    assert first.meta["coverage_deg"] == pytest.approx(60.0, abs=0.5)
    for s in full:
        assert len(s) == 16 * 1800  # 360 deg / 0.2 deg per sequence, every point valid
        assert s.meta["starts_at_wrap"] and s.meta["ends_at_wrap"]
        assert s.meta["rpm"] == pytest.approx(0.4 / 110.592e-6 / 6.0, rel=1e-3)
        assert s.duration == pytest.approx(1799 * 55.296e-6 + 15 * 2.304e-6, abs=1e-6)
        assert s.duration < 60.0 / s.meta["rpm"]
        assert s.t_offset.dtype == np.float32 and s.t_offset[0] == 0.0 and np.all(np.diff(s.t_offset) >= 0)
        a = np.degrees(np.arctan2(-s.xyz[:, 1], s.xyz[:, 0])) % 360.0  # clockwise azimuth
        assert a[:16].max() < 1.0 and a[-16:].min() > 359.0
        assert s.ring.dtype == np.int16 and s.intensity.dtype == np.float32 and s.xyz.dtype == np.float32
    # the first full sweep starts at the wrap: 60 deg after 300 = 150 blocks = 12.5 packets
    assert full[0].stamp == pytest.approx(100.0 + 150 * 110.592e-6, abs=1e-9)
    assert full[1].stamp - full[0].stamp == pytest.approx(1800 * 55.296e-6, abs=1e-7)
    assert dec.stats.n_sweeps == 4 and dec.stats.n_points == sum(len(s) for s in scans)
    assert all(type(v) in (int, float, bool, str) for s in scans for v in s.meta.values())  # plain, YAML/JSON-able


def test_sweep_returned_by_the_packet_that_ends_it():
    # az0 = 123.45 deg: block 591 (packet 49, block 3) is at 359.85 deg, so its second sequence
    # (+0.2 deg) wraps inside the packet; the next wraps are 75 packets later
    dec = Vlp16Decoder()
    ended = [i for i, (d, s) in enumerate(spinning_stream(180, az0=12345)) if dec.add_packet(d, s)]
    assert ended == [49, 124]
    dec = Vlp16Decoder()
    ended = [i for i, (d, s) in enumerate(spinning_stream(200, az0=30000)) if dec.add_packet(d, s)]
    assert ended == [12, 87, 162]  # block 150 = packet 12, block 6 is at 0 deg


def test_batches_equal_single_packets_and_deterministic():
    stream = spinning_stream(180, az0=12345)  # 236.55 deg + one turn + 267 deg
    single, _ = decode_all(stream)
    dec = Vlp16Decoder()
    batched = []
    for i in range(0, len(stream), 37):
        chunk = stream[i:i + 37]
        batched += dec.add_packets([d for d, _ in chunk], [s for _, s in chunk])
    batched += dec.flush()
    dec = Vlp16Decoder()  # rosbags hands VelodyneScan packets over as uint8 arrays
    arrays = [dec.add_packet(np.frombuffer(d, np.uint8).copy(), s) for d, s in stream]
    arrays = [x for xs in arrays for x in xs] + dec.flush()
    assert len(single) == len(batched) == len(arrays) == 3
    assert all(np.array_equal(a.xyz, b.xyz) for a, b in zip(single, arrays, strict=True))
    for a, b in zip(single, batched, strict=True):
        assert a.stamp == b.stamp and a.meta == b.meta
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.t_offset, b.t_offset)


def dual_stream(n_packets: int, az0: int = 0, stamp0: float = 20.0):
    """Dual-return packets: 6 block pairs per packet, STEP per pair; odd blocks 3 m and brighter,
    except lasers 0-3 whose second return repeats the last one."""
    dist = np.zeros((12, 32), np.uint16)
    refl = np.zeros((12, 32), np.uint8)
    dist[0::2], refl[0::2] = 4000, 50
    dist[1::2], refl[1::2] = 1500, 200
    for ch in (0, 1, 2, 3, 16, 17, 18, 19):
        dist[1::2, ch], refl[1::2, ch] = 4000, 50
    out = []
    for p in range(n_packets):
        az = np.repeat((az0 + STEP * (6 * p + np.arange(6))) % 36000, 2)
        out.append((make_packet(az, dist, refl, ts_us=int(round(p * 6 * 110.592)), mode=0x39),
                    stamp0 + p * 6 * 110.592e-6))
    return out


def test_dual_return_sweeps_and_index(tmp_path):
    stream = dual_stream(330, az0=9000)  # 150 packets per turn: 270 deg, one turn, 162 deg
    for mode, per_firing in (("dual", 2 * 16 - 4), ("strongest", 16), ("last", 16)):
        scans, _ = decode_all(stream, Vlp16Decoder(return_mode=mode))
        full = [s for s in scans if not s.meta["partial"]]
        assert len(scans) == 3 and len(full) == 1 and full[0].meta["packet_return_mode"] == "dual"
        assert len(full[0]) == 1800 * per_firing  # 1800 firing sequences per turn
        assert np.all(np.diff(full[0].t_offset) >= 0)
        assert full[0].meta["rpm"] == pytest.approx(602.8, rel=1e-3)
        ranges = np.round(np.linalg.norm(full[0].xyz, axis=1), 1)
        assert set(ranges) == {"dual": {3.0, 8.0}, "strongest": {3.0, 8.0}, "last": {8.0}}[mode]
    ds = PcapDataset(write_pcap(tmp_path / "d.pcap", stream), return_mode="dual")
    got = list(ds)
    assert ds.topics()["lidar"].count == len(got) == len(scans)
    np.testing.assert_array_equal(got[1].xyz, decode_all(stream, Vlp16Decoder(return_mode="dual"))[0][1].xyz)


def test_hour_wrap_of_packet_clock():
    t0 = 3_600_000_000 - 150_000.0  # 150 ms before the hour: the full sweep (100..200 ms) crosses it
    scans, dec = decode_all(spinning_stream(160, az0=0, t0_us=t0))
    full = [s for s in scans if not s.meta["partial"]]
    assert len(full) == 1 and dec.stats.n_time_jumps == 0
    assert full[0].duration == pytest.approx(1799 * 55.296e-6 + 15 * 2.304e-6, abs=2e-6)
    assert np.all(np.diff(full[0].t_offset) >= 0)


def test_clock_jump_closes_sweep():
    stream = spinning_stream(120, az0=0)
    late = [(d[:1200] + struct.pack("<I", struct.unpack_from("<I", d, 1200)[0] + 2_000_000) + d[1204:], s)
            for d, s in stream[60:]]  # the packet clock jumps 2 s ahead at packet 60
    scans, dec = decode_all(stream[:60] + late)
    assert dec.stats.n_time_jumps == 1
    assert scans[0].meta["partial"] and not scans[0].meta["ends_at_wrap"]
    assert all(s.duration < 0.11 for s in scans)
    assert scans[1].meta["partial"] and not scans[1].meta["starts_at_wrap"]  # restarts at the jump


def test_decode_packets_vectorised_matches_single():
    stream = spinning_stream(5, az0=1000)
    many = decode_packets([d for d, _ in stream])
    ones = [decode_packet(d) for d, _ in stream]
    np.testing.assert_array_equal(many.xyz, np.concatenate([p.xyz for p in ones]))
    np.testing.assert_array_equal(many.packet, np.repeat(np.arange(5), 384))


# -- pcap files ---------------------------------------------------------------------------------

def write_pcap(path: Path, payloads, link: str = "eth", byte_order: str = "<", ns: bool = False,
               port: int = 2368) -> Path:
    """Minimal libpcap writer: UDP over IPv4 (IPv6 for "ipv6") in Ethernet (optionally VLAN-tagged),
    Linux SLL / SLL2 or raw-IP frames."""
    magic = 0xA1B23C4D if ns else 0xA1B2C3D4
    linktype = {"eth": 1, "vlan": 1, "ipv6": 1, "sll": 113, "sll2": 276, "raw": 101}[link]
    out = [struct.pack(byte_order + "IHHiIII", magic, 2, 4, 0, 0, 65535, linktype)]
    for data, stamp in payloads:
        dport = port if len(data) != 512 else 8308
        udp = struct.pack(">HHHH", 2368, dport, 8 + len(data), 0) + data
        if link == "ipv6":
            ip = struct.pack(">IHBB16s16s", 6 << 28, len(udp), 17, 64, bytes(16), bytes(16)) + udp
        else:
            ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0x4000, 64, 17, 0, bytes(4), bytes(4)) + udp
        if link == "sll":
            frame = struct.pack(">HHH8sH", 0, 1, 6, bytes(8), 0x0800) + ip
        elif link == "sll2":
            frame = struct.pack(">HHIHBB8s", 0x0800, 0, 2, 1, 0, 6, bytes(8)) + ip
        elif link == "raw":
            frame = ip
        elif link == "vlan":
            frame = bytes(12) + struct.pack(">HHH", 0x8100, 5, 0x0800) + ip
        else:
            frame = bytes(12) + struct.pack(">H", 0x86DD if link == "ipv6" else 0x0800) + ip
        sec = int(stamp)
        frac = int(round((stamp - sec) * (1e9 if ns else 1e6)))
        out.append(struct.pack(byte_order + "IIII", sec, frac, len(frame), len(frame)) + frame)
    path.write_bytes(b"".join(out))
    return path


@pytest.mark.parametrize("link,byte_order,ns", [("eth", "<", False), ("vlan", ">", False), ("sll", "<", True),
                                                ("sll2", ">", True), ("raw", "<", False), ("ipv6", "<", False)])
def test_pcap_variants_decode_like_the_decoder(tmp_path, link, byte_order, ns):
    stream = spinning_stream(170, az0=20000, stamp0=1000.0)
    stream = [(d, round(s, 6)) for d, s in stream]
    with_pos = stream[:50] + [(bytes(512), stream[50][1])] + stream[50:]
    ds = PcapDataset(write_pcap(tmp_path / "x.pcap", with_pos, link, byte_order, ns))
    assert isinstance(ds, Dataset) and ds.sensors == {"lidar"} and ds.calibration is None
    assert ds.counts["data_packets"] == 170 and ds.counts["position_packets"] == 1
    expect, _ = decode_all(stream)
    got = list(ds)
    assert ds.topics()["lidar"].count == len(got) == len(expect) == 3  # 160 deg, one turn, 296 deg
    for a, b in zip(expect, got, strict=True):
        assert a.stamp == pytest.approx(b.stamp, abs=1e-9)
        np.testing.assert_array_equal(a.xyz, b.xyz)
    t0, t1 = ds.time_range
    assert t0 == pytest.approx(got[0].stamp, abs=1e-4) and t1 == pytest.approx(got[-1].stamp, abs=1e-4)


def test_pcap_seek_reads_from_the_packet_offset(tmp_path):
    stream = spinning_stream(400, az0=5000, stamp0=50.0)
    ds = PcapDataset(write_pcap(tmp_path / "s.pcap", stream))
    all_scans = list(ds)
    assert len(all_scans) == 6  # 310 deg, 4 turns, 170 deg
    mid = all_scans[3]
    got = list(ds.read(mid.stamp, all_scans[5].stamp))
    assert [s.stamp for s in got] == [all_scans[3].stamp, all_scans[4].stamp]
    np.testing.assert_array_equal(got[0].xyz, mid.xyz)
    assert got[0].meta == mid.meta
    assert ds.sweeps.first_packet[3] > 100  # the read started deep in the file
    assert list(ds.read(kinds=["imu"])) == []
    assert ds.sweep(5).stamp == all_scans[5].stamp


def test_pcap_skips_odd_sizes_and_names_bad_packets(tmp_path):
    stream = spinning_stream(300, az0=0, stamp0=10.0)
    bad = 250
    stream[bad] = (stream[bad][0][:-1] + b"\x28", stream[bad][1])  # a VLP-32C packet among VLP-16 ones
    odd = [(bytes(1000), stream[100][1])]  # port 2368 but not 1206 bytes: skipped, counted
    ds = PcapDataset(write_pcap(tmp_path / "b.pcap", stream[:100] + odd + stream[100:]))
    assert ds.counts["wrong_size_on_port"] == 1 and ds.counts["data_packets"] == 300
    assert len(list(ds.read(end=ds.sweeps.stamp[2]))) == 2  # sweeps before the bad packet decode
    with pytest.raises(DataError, match=f"0x28.*#{bad}"):  # after a seek, still the file's index
        list(ds.read(ds.sweeps.stamp[3] - 1e-3))


def test_pcapng_and_truncated_and_empty(tmp_path):
    ng = tmp_path / "a.pcapng"
    ng.write_bytes(struct.pack("<I", 0x0A0D0D0A) + bytes(40))
    with pytest.raises(DataError, match="editcap"):
        scan_pcap(ng)
    p = write_pcap(tmp_path / "t.pcap", spinning_stream(100))
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(p.read_bytes()[:-500])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        idx = scan_pcap(cut)
    assert idx.truncated and idx.n_records == 99 and any("truncated" in str(x.message) for x in w)
    other = write_pcap(tmp_path / "o.pcap", spinning_stream(10), port=9999)
    with pytest.raises(DataError, match="no VLP-16 data packets"):
        PcapDataset(other)
    assert len(PcapDataset(other, port=9999).packet_offset) == 10


# -- real captures ------------------------------------------------------------------------------

def test_real_mrpt_close_scene(shared):
    ds = PcapDataset(shared(*MRPT))
    scans = list(ds)
    assert ds.topics()["lidar"].count == len(scans) == 5
    assert ds.counts["position_packets"] == 57 and ds.counts["data_packets"] == 293
    full = [s for s in scans if not s.meta["partial"]]
    assert len(full) == 3
    for s in full:
        assert np.unique(s.ring).tolist() == list(range(16))
        assert 28_000 <= s.meta["n_raw"] == len(s) + s.meta["n_invalid"] <= 30_000  # 16 x ~1808 firings
        assert s.meta["rpm"] == pytest.approx(600, abs=10)
        assert 0 <= s.t_offset.min() and s.duration <= 1.001 * 60.0 / s.meta["rpm"]  # one period (+ last firing)
        assert np.linalg.norm(s.xyz, axis=1).max() <= 3.0  # the close scene: everything within ~2.8 m
        elev = np.degrees(np.arctan2(s.xyz[:, 2], np.hypot(s.xyz[:, 0], s.xyz[:, 1])))
        med = [np.median(elev[s.ring == r]) for r in range(16)]
        assert np.all(np.diff(med) > 0)  # ring 0 lowest .. ring 15 highest
    stamps = np.array([s.stamp for s in full])
    np.testing.assert_allclose(np.diff(stamps), 0.1, atol=0.002)
    again = list(PcapDataset(shared(*MRPT)).read(full[1].stamp, full[1].stamp + 1e-3))
    assert len(again) == 1 and again[0].meta == full[1].meta
    np.testing.assert_array_equal(again[0].xyz, full[1].xyz)  # seek == sequential, deterministic


def test_real_rust_long_range(shared):
    ds = PcapDataset(shared(*RUST))
    scans = list(ds)
    assert len(scans) == 2 and all(s.meta["partial"] for s in scans)  # one turn cut by the wrap
    assert sum(s.meta["coverage_deg"] for s in scans) == pytest.approx(400, abs=5)
    assert scans[0].meta["product_byte"] == 0x21  # early VLP-16 firmware
    for s in scans:
        assert np.unique(s.ring).tolist() == list(range(16))
        assert s.duration <= s.meta["coverage_deg"] / 360.0 * 60.0 / s.meta["rpm"] + 1e-4
        r = np.linalg.norm(s.xyz, axis=1)
        assert r.min() >= 0.3 and r.max() <= 130.0
        assert 60.0 < np.percentile(r, 99.9) < 85.0  # open scene: ranges to ~83 m


def stalled_stream(n_spin: int, n_stall: int, n_after: int, az0: int = 0, stamp0: float = 100.0):
    """Spin for n_spin packets, stall (constant azimuth) for n_stall, spin again for n_after."""
    spin = spinning_stream(n_spin + n_stall + n_after, az0=az0, stamp0=stamp0)
    stop_az = (az0 + STEP * (12 * n_spin - 1)) % 36000
    out = spin[:n_spin]
    for p in range(n_spin, n_spin + n_stall):
        ts = int(round(p * PACKET_US))
        out.append((make_packet(np.full(12, stop_az), 5000, ts_us=ts), spin[p][1]))
    for p in range(n_spin + n_stall, n_spin + n_stall + n_after):  # turns on from where it stopped
        az = (stop_az + STEP * (12 * (p - n_spin - n_stall) + 1 + np.arange(12))) % 36000
        out.append((make_packet(az, 5000, ts_us=int(round(p * PACKET_US))), spin[p][1]))
    return out


def test_stalled_motor_sweeps_are_capped(tmp_path):
    # 1.5 turns, then the azimuth stands still for 1.0 s (754 packets), then 1.5 turns again
    stream = [(d, round(t, 6)) for d, t in stalled_stream(113, 754, 113, az0=0)]  # pcap stamps are in us
    scans, dec = decode_all(stream)
    capped = [s for s in scans if s.meta["capped"]]
    stall_s = 100.0 + (113 + 754) * PACKET_US * 1e-6 - scans[1].stamp  # from the last wrap to the restart
    assert len(capped) == int(stall_s // 0.3) == dec.stats.n_capped == 3
    for s in capped:
        assert s.meta["partial"] and not s.meta["ends_at_wrap"] and 0.2999 < s.duration < 0.3 + 16 * 2.304e-6
        assert s.meta["notes"] and "without an azimuth wrap" in s.meta["notes"][0]
    assert capped[1].meta["coverage_deg"] == 0.0  # still motor: one azimuth, emitted anyway
    assert all(b.stamp - a.stamp == pytest.approx(0.3, abs=1e-4) for a, b in zip(capped[:-1], capped[1:], strict=True))
    # nothing is lost: every return (5000 x 2 mm = 10 m, all valid) is in a sweep, except the 24
    # sequences after the last wrap (a 4.8 deg partial, dropped as usual)
    assert sum(len(s) for s in scans) == (len(stream) - 1) * 12 * 32 and dec.stats.n_small_dropped == 1
    one_by_one = Vlp16Decoder()
    batched = one_by_one.add_packets([d for d, _ in stream], [t for _, t in stream]) + one_by_one.flush()
    assert [s.stamp for s in batched] == [s.stamp for s in scans]
    # the pcap index cuts the same sweeps, and a seek into the stall gives the same sweeps as a full read
    ds = PcapDataset(write_pcap(tmp_path / "stall.pcap", stream))
    full = list(ds)
    assert [s.stamp for s in full] == pytest.approx([s.stamp for s in scans], abs=1e-9)
    assert ds.topics()["lidar"].notes["capped_sweeps"] == 3 == int(ds.sweeps.capped.sum())
    assert len(ds.warnings) == 1 and "3 sweep(s) closed after 0.3 s" in ds.warnings[0]
    k = next(i for i, s in enumerate(full) if s.meta["capped"]) + 2  # the 3rd capped sweep
    got = list(ds.read(full[k].stamp - 1e-6, full[k].stamp + 1e-3))
    assert len(got) == 1 and got[0].stamp == full[k].stamp and got[0].meta == full[k].meta
    np.testing.assert_array_equal(got[0].xyz, full[k].xyz)
    # a normally spinning sensor is never capped, also at the slowest rate (300 rpm: 0.2 s a turn)
    slow = Vlp16Decoder()
    assert 0.2 < 0.3 == slow.max_sweep_s
    with pytest.raises(DataError, match="max_sweep_s"):
        Vlp16Decoder(max_sweep_s=0.0)


def test_info_reports_capped_sweeps(tmp_path):
    import subprocess
    import sys

    path = write_pcap(tmp_path / "stall.pcap", stalled_stream(113, 754, 113))
    r = subprocess.run([sys.executable, "-m", "lvio", "info", str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "Traceback" not in r.stderr
    assert "3 sweep(s) closed after 0.3 s without an azimuth wrap" in r.stdout
