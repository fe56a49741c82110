"""Velodyne VLP-16 data-packet decoding and sweep assembly (no ROS).

Packet layout (VLP-16 User Manual 63-9243, "Data Packet Format"): a 1206-byte UDP payload of
12 data blocks of 100 bytes (flag 0xFFEE, azimuth uint16 in 0.01 deg, 32 channels of distance
uint16 x 2 mm + reflectivity uint8), a uint32 timestamp (us past the hour, the time of the
packet's first firing) and two factory bytes (return mode 0x37 strongest / 0x38 last /
0x39 dual; product 0x22 VLP-16). A block holds two firing sequences of the 16 lasers.

Timing ("Precise Data Point Time Calculation"): the point of laser ``l`` in firing sequence
``s`` fires ``55.296 us * s + 2.304 us * l`` after the packet timestamp; single return: sequence
``s = 2 * block + half``; dual return: the two blocks of a pair share a sequence,
``s = 2 * (block // 2) + half``.

Azimuth ("Precise Azimuth Calculation"): the block azimuth is that of laser 0 of its first
sequence; a point's azimuth is interpolated with the gap to the next block (the next block
*pair* in dual mode; the last block reuses the previous gap)::

    a = a_block + gap * (55.296 * half + 2.304 * l) / 110.592      (the second sequence starts
                                                                     half way to the next block)

Coordinates follow the ROS ``velodyne_pointcloud`` driver (``RawData::unpack_vlp16``): x
forward, y left, z up, azimuth ``a`` measured clockwise from x seen from above, elevation ``w``
and the per-laser vertical offset ``v`` (VLP16db.yaml ``vert_offset_correction``)::

    d_xy = r cos(w) - v sin(w);   x = d_xy cos(a);   y = -d_xy sin(a);   z = r sin(w) + v cos(w)

(The ROS driver rounds ``a`` to 0.01 deg for its sine tables; here it is exact. The
``velodyne_decoder`` package shifts z by ``v`` instead, up to 2.9 mm away at +-15 deg.)
Ring = laser index sorted by elevation (0 = -15 deg, lowest beam; 15 = +15 deg).
Product byte: 0x22 (VLP-16 / Puck LITE) is decoded; early VLP-16 firmware sends 0x21 (the
HDL-32E's byte), accepted only when the block azimuth step means 300..1200 rpm with VLP-16
timing; any other product raises.
Dual return: even blocks hold the last return, odd blocks the strongest (or, when the strongest
is the last, the second strongest). ``strongest`` takes the odd block only where its
reflectivity is higher (the ROS rule), ``last`` the even block, ``dual`` both, dropping the
second when it is identical to the first.

Sweeps are cut where the azimuth of consecutive firing sequences falls by more than 180 deg
(the 360 -> 0 wrap). A sweep's stamp is the time of its first point; per-point times are in
``LidarScan.t_offset`` (float32 s since the stamp). The given packet ``stamp`` (capture time or
ROS packet stamp, taken as the time of the packet's first firing) sets the clock once per
sweep; within the sweep the packets' own microsecond timestamps give the relative times (the
hour wrap is handled; a jump of more than 1 s closes the sweep as partial and re-anchors).
A motor that stalls (constant azimuth) or turns too slowly never wraps: a sweep is therefore
closed once its firing sequences span ``max_sweep_s`` (default 0.3 s: 1.5x the slowest VLP-16
rotation, 300 rpm = 0.2 s, so a real turn is never cut) and emitted with ``meta["capped"]``,
whatever its azimuth coverage, and counted in ``DecoderStats.n_capped``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from lvio.errors import DataError
from lvio.records import LidarScan

ReturnMode = Literal["strongest", "last", "dual"]

PACKET_SIZE = 1206
POSITION_PACKET_SIZE = 512
N_BLOCKS = 12
N_LASERS = 16
FIRING_US = 2.304  # between consecutive lasers of one sequence
SEQUENCE_US = 55.296  # one firing sequence of 16 lasers (incl. recharge)
BLOCK_US = 2 * SEQUENCE_US  # 110.592 us: two sequences per block
DISTANCE_RES_M = 0.002
BLOCK_FLAG = 0xEEFF  # bytes FF EE read little-endian
HOUR_US = 3_600_000_000
MAX_SWEEP_S = 0.3  # a sweep without an azimuth wrap is closed after this long (300 rpm turn = 0.2 s)

#: Laser elevation (deg) by laser id (channel order in a firing sequence), VLP-16 manual table.
ELEVATION_DEG = np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15], dtype=np.float64)
#: Vertical offset (m) of each laser's origin, VLP-16 manual / ROS VLP16db.yaml.
VERTICAL_OFFSET_M = np.array([11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1,
                              5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2]) * 1e-3
#: Ring (0 = lowest beam) of each laser id.
RING_OF_LASER = np.argsort(np.argsort(ELEVATION_DEG)).astype(np.int16)

RETURN_MODES = {0x37: "strongest", 0x38: "last", 0x39: "dual"}
PRODUCTS = {0x21: "HDL-32E", 0x22: "VLP-16", 0x24: "Puck Hi-Res", 0x28: "VLP-32C", 0x31: "Velarray",
            0xA1: "VLS-128"}
#: Rotation rates a VLP-16 can run at (300..1200 rpm), with a margin; used to tell a VLP-16
#: with early firmware (product byte 0x21) from an HDL-32E.
_RPM_RANGE = (280.0, 1260.0)

_COS_W = np.cos(np.deg2rad(ELEVATION_DEG))
_SIN_W = np.sin(np.deg2rad(ELEVATION_DEG))
_LASER_US = FIRING_US * np.arange(N_LASERS)
_COS_W32, _SIN_W32, _VOFF32 = (x.astype(np.float32) for x in (_COS_W, _SIN_W, VERTICAL_OFFSET_M))


@dataclass(frozen=True)
class Vlp16Packets:
    """Decoded data packets: M points in firing (time) order, zero-range points included.

    Per packet (P,): timestamp_us int64 (us past the hour), return_mode (of all P packets),
    product. Per point (M,): packet (int32 index into the P packets), distance float32 m
    (0 = no return), reflectivity uint8, laser uint8 id, ring int16, azimuth float64 deg in
    [0, 360), t_us float64 us since its packet's timestamp, sequence int32 (firing sequence,
    counted over the whole batch), return_id uint8 (0: the only / the last return, 1: the
    dual-mode second block), xyz (M, 3) float32. Per firing sequence (S,): seq_packet,
    seq_azimuth (deg of laser 0), seq_t_us (us since its packet's timestamp).
    """

    timestamp_us: np.ndarray
    return_mode: str
    product: int
    packet: np.ndarray
    distance: np.ndarray
    reflectivity: np.ndarray
    laser: np.ndarray
    ring: np.ndarray
    azimuth: np.ndarray
    t_us: np.ndarray
    sequence: np.ndarray
    return_id: np.ndarray
    xyz: np.ndarray
    seq_packet: np.ndarray
    seq_azimuth: np.ndarray
    seq_t_us: np.ndarray

    def __len__(self) -> int:
        return len(self.distance)


def polar_to_xyz(distance: np.ndarray, azimuth_deg: np.ndarray, laser: np.ndarray | None = None) -> np.ndarray:
    """ROS velodyne_pointcloud convention (module docstring): x forward, y left, z up.

    ``laser`` gives each point's laser id; None means the laser runs along the last axis of
    ``distance`` / ``azimuth_deg`` (16 long), which avoids gathers. Computed in float32 (the
    output type): angle error ~1e-7 rad, 0.02 mm at 130 m.
    """
    if laser is None:
        cw, sw, v = _COS_W32, _SIN_W32, _VOFF32
    else:
        cw, sw, v = _COS_W32[laser], _SIN_W32[laser], _VOFF32[laser]
    a = np.deg2rad(azimuth_deg).astype(np.float32)
    r = np.asarray(distance, np.float32)
    d_xy = r * cw - v * sw
    out = np.empty((*np.broadcast_shapes(r.shape, a.shape), 3), np.float32)
    np.multiply(d_xy, np.cos(a), out=out[..., 0])
    np.multiply(d_xy, np.sin(a), out=out[..., 1])
    np.negative(out[..., 1], out=out[..., 1])
    out[..., 2] = r * sw + v * cw
    return out


def _where(index: int | None) -> str:
    return f"VLP-16 packet #{index}" if index is not None else "VLP-16 packet"


def _idx(index: int | np.ndarray, p: int) -> int:
    """Stream index of the batch's packet ``p`` (``index``: of the first packet, or one per packet)."""
    return int(index[p]) if isinstance(index, np.ndarray) else int(index) + p


def block_gaps(az_cdeg: np.ndarray) -> np.ndarray:
    """Azimuth step (0.01 deg) from each block (or block pair) to the next; last reuses the previous.

    ``az_cdeg`` has the blocks on its last axis (one packet or a stack of packets).
    """
    gap = np.mod(np.diff(az_cdeg.astype(np.int64), axis=-1), 36000)
    return np.concatenate([gap, gap[..., -1:]], axis=-1).astype(np.float64)


def sequence_azimuths(block_az_cdeg: np.ndarray, dual: bool) -> np.ndarray:
    """Azimuth (deg, [0, 360)) of laser 0 of each firing sequence, in time order.

    block_az_cdeg: (..., 12) raw block azimuths. Returns (..., 24) single / (..., 12) dual.
    Shared by the decoder and the pcap index so both cut sweeps at the same place.
    """
    az = block_az_cdeg[..., 0::2] if dual else block_az_cdeg
    gap = block_gaps(az)
    seq = az[..., :, None].astype(np.float64) + gap[..., :, None] * np.array([0.0, 0.5])
    return np.mod(seq, 36000.0).reshape(*az.shape[:-1], -1) / 100.0


def _u16(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return lo.astype(np.uint16) | (hi.astype(np.uint16) << 8)


def _check_product(product: int, gap_cdeg: np.ndarray, index: int | None) -> None:
    if product == 0x22:
        return
    if product == 0x21:
        # Early VLP-16 firmware reports 0x21 like the HDL-32E; the block azimuth step tells them
        # apart: a VLP-16 block lasts 110.592 us, so its step maps to 300..1200 rpm (an HDL-32E
        # below 720 rpm maps below 300).
        rpm = float(np.median(gap_cdeg)) / 100.0 / (BLOCK_US * 1e-6) / 6.0
        if _RPM_RANGE[0] <= rpm <= _RPM_RANGE[1]:
            return
        raise DataError(f"product byte 0x21 (HDL-32E) and a block azimuth step that means {rpm:.0f} rpm "
                        "with VLP-16 timing", _where(index), "this is not a VLP-16 capture")
    raise DataError(f"product byte 0x{product:02X} ({PRODUCTS.get(product, 'unknown')}) is not a VLP-16",
                    _where(index), "only VLP-16 (0x22) packets are decoded")


def _check_batch(buf: np.ndarray, first_index: int | np.ndarray) -> tuple[int, int]:
    """Validate a (P, 1206) stack; return (return-mode byte, product byte) shared by all P."""
    blocks = buf[:, : N_BLOCKS * 100].reshape(len(buf), N_BLOCKS, 100)
    bad = np.argwhere(_u16(blocks[:, :, 0], blocks[:, :, 1]) != BLOCK_FLAG)
    if bad.size:
        p, b = (int(x) for x in bad[0])
        raise DataError(f"block {b} has flag 0x{int(_u16(blocks[p, b, 0], blocks[p, b, 1])):04X}, expected 0xEEFF "
                        "(not a VLP-16 data packet)", _where(_idx(first_index, p)),
                        "check the sensor model; only VLP-16 / Puck LITE packets are decoded")
    modes, products = buf[:, 1204], buf[:, 1205]
    for p in np.flatnonzero((modes != modes[0]) | (products != products[0]))[:1]:
        raise DataError(f"return mode / product bytes change within a batch (0x{modes[0]:02X}/0x{products[0]:02X} -> "
                        f"0x{modes[p]:02X}/0x{products[p]:02X})", _where(_idx(first_index, int(p))),
                        "decode such packets in separate batches (Vlp16Decoder.add_packets does)")
    if int(modes[0]) not in RETURN_MODES:
        raise DataError(f"unknown return-mode byte 0x{int(modes[0]):02X} (0x37 strongest, 0x38 last, 0x39 dual)",
                        _where(_idx(first_index, 0)), "the packet is corrupt or not from a VLP-16")
    return int(modes[0]), int(products[0])


def _as_stack(packets: bytes | list[bytes] | np.ndarray, first_index: int | np.ndarray) -> np.ndarray:
    if isinstance(packets, np.ndarray):
        buf = packets.reshape(-1, packets.shape[-1]) if packets.ndim else packets
    elif isinstance(packets, (bytes, bytearray, memoryview)):
        buf = np.frombuffer(packets, np.uint8)[None]
    else:
        sizes = [len(p) for p in packets]
        for i, n in enumerate(sizes):
            if n != PACKET_SIZE:
                raise DataError(f"data packet has {n} bytes, a VLP-16 data packet has {PACKET_SIZE}",
                                _where(_idx(first_index, i)), "pass only UDP port-2368 payloads of 1206 bytes")
        buf = np.frombuffer(b"".join(packets), np.uint8).reshape(len(packets), PACKET_SIZE)
    if buf.ndim != 2 or buf.shape[1] != PACKET_SIZE:
        raise DataError(f"data packet has {buf.shape[-1]} bytes, a VLP-16 data packet has {PACKET_SIZE}",
                        _where(_idx(first_index, 0)), "pass only UDP port-2368 payloads of 1206 bytes")
    return buf


def decode_packets(packets: list[bytes] | np.ndarray, return_mode: ReturnMode = "strongest",
                   first_index: int | np.ndarray = 0) -> Vlp16Packets:
    """Decode P VLP-16 data packets of one return mode at once (vectorised over packets and points).

    ``return_mode`` selects returns from dual-return packets; single-return packets must be in
    the mode asked for (``dual`` accepts either). ``first_index`` names packets in errors.
    """
    if return_mode not in ("strongest", "last", "dual"):
        raise DataError(f"unknown return_mode '{return_mode}'", _where(_idx(first_index, 0)), "use strongest, last or dual")
    buf = _as_stack(packets, first_index)
    mode_byte, product = _check_batch(buf, first_index)
    pkt_mode = RETURN_MODES[mode_byte]
    if pkt_mode != "dual" and return_mode not in (pkt_mode, "dual"):
        raise DataError(f"the sensor sent {pkt_mode}-return packets but return_mode='{return_mode}' was asked",
                        _where(_idx(first_index, 0)), f"use return_mode='{pkt_mode}' (or 'dual')")
    dual = pkt_mode == "dual"
    n = len(buf)
    blocks = buf[:, : N_BLOCKS * 100].reshape(n, N_BLOCKS, 100)
    az_block = _u16(blocks[:, :, 2], blocks[:, :, 3])
    bad = np.argwhere(az_block >= 36000)
    if bad.size:
        raise DataError(f"block azimuth {int(az_block[tuple(bad[0])])} >= 36000 (0.01 deg)",
                        _where(_idx(first_index, int(bad[0][0]))), "the packet is corrupt")
    ch = blocks[:, :, 4:].reshape(n, N_BLOCKS, 2, N_LASERS, 3)  # packet, block, half, laser, bytes
    dist = _u16(ch[..., 0], ch[..., 1])
    refl = ch[..., 2]
    az_used = az_block[:, 0::2] if dual else az_block
    gap = block_gaps(az_used)  # (P, B)
    if product != 0x22:
        _check_product(product, gap, _idx(first_index, 0))
    nb = az_used.shape[1]
    t_in_block = SEQUENCE_US * np.arange(2)[:, None] + _LASER_US[None, :]  # (2, 16)
    az = np.mod(az_used[:, :, None, None] + gap[:, :, None, None] * (t_in_block / BLOCK_US), 36000.0) / 100.0
    shape = (n, nb, 2, N_LASERS)
    t_us = np.broadcast_to(BLOCK_US * np.arange(nb)[:, None, None] + t_in_block, shape)
    seq = np.broadcast_to((2 * nb * np.arange(n, dtype=np.int32)[:, None, None, None]
                           + (2 * np.arange(nb, dtype=np.int32)[:, None] + np.arange(2))[:, :, None]), shape)
    laser = np.broadcast_to(np.arange(N_LASERS, dtype=np.uint8), shape)
    pidx = np.broadcast_to(np.arange(n, dtype=np.int32)[:, None, None, None], shape)
    keep = None
    if not dual:
        d, r, rid = dist, refl, np.zeros(shape, np.uint8)
    else:
        d_last, d_odd, r_last, r_odd = dist[:, 0::2], dist[:, 1::2], refl[:, 0::2], refl[:, 1::2]
        if return_mode == "last":
            d, r, rid = d_last, r_last, np.zeros(shape, np.uint8)
        elif return_mode == "strongest":
            odd = r_odd > r_last  # ROS rule: the odd block only where it is brighter
            d, r, rid = np.where(odd, d_odd, d_last), np.where(odd, r_odd, r_last), odd.astype(np.uint8)
        else:  # both returns per firing, the second dropped when identical to the first
            d, r = np.stack([d_last, d_odd], -1), np.stack([r_last, r_odd], -1)
            rid = np.broadcast_to(np.array([0, 1], np.uint8), d.shape)
            keep = np.stack([np.ones(shape, bool), (d_odd != d_last) | (r_odd != r_last)], -1).ravel()
            az, t_us, seq, laser, pidx = (np.repeat(x[..., None], 2, -1) for x in (az, t_us, seq, laser, pidx))

    def flat(x: np.ndarray) -> np.ndarray:
        return x.ravel() if keep is None else x.ravel()[keep]

    d_m = d.astype(np.float32) * np.float32(DISTANCE_RES_M)
    if keep is None:  # xyz on the (..., laser) grid: per-laser constants broadcast, no gathers
        xyz = polar_to_xyz(d_m, az).reshape(-1, 3)
    else:  # (..., laser, return): put the laser axis last for the grid, then back
        xyz = polar_to_xyz(d_m.swapaxes(-1, -2), az.swapaxes(-1, -2)).swapaxes(-2, -3).reshape(-1, 3)[keep]
    distance = flat(d_m)
    azimuth, laser_f = flat(az), flat(laser)
    seq_az = np.mod(az_used[:, :, None] + gap[:, :, None] * np.array([0.0, 0.5]), 36000.0).reshape(-1) / 100.0
    ts = buf[:, 1200:1204].astype(np.uint32)
    return Vlp16Packets(
        timestamp_us=(ts[:, 0] | ts[:, 1] << 8 | ts[:, 2] << 16 | ts[:, 3] << 24).astype(np.int64),
        return_mode=pkt_mode, product=product, packet=flat(pidx), distance=distance,
        reflectivity=np.ascontiguousarray(flat(r)), laser=laser_f, ring=RING_OF_LASER[laser_f], azimuth=azimuth,
        t_us=flat(t_us), sequence=flat(seq), return_id=np.ascontiguousarray(flat(rid)),
        xyz=xyz,
        seq_packet=np.repeat(np.arange(n, dtype=np.int32), 2 * nb), seq_azimuth=seq_az,
        seq_t_us=np.tile(SEQUENCE_US * np.arange(2 * nb), n),
    )


def decode_packet(data: bytes, return_mode: ReturnMode = "strongest", index: int | None = None) -> Vlp16Packets:
    """Decode one 1206-byte VLP-16 data packet (see :func:`decode_packets`; P = 1)."""
    if len(data) != PACKET_SIZE:
        raise DataError(f"data packet has {len(data)} bytes, a VLP-16 data packet has {PACKET_SIZE}",
                        _where(index), "pass only UDP port-2368 payloads of 1206 bytes")
    return decode_packets(np.frombuffer(data, np.uint8)[None], return_mode, index or 0)


@dataclass
class DecoderStats:
    """What the decoder has seen (health as data)."""

    n_packets: int = 0  # data packets decoded
    n_position_packets: int = 0  # 512-byte position/GPS packets skipped
    n_sweeps: int = 0  # sweeps emitted
    n_small_dropped: int = 0  # partial sweeps below min_partial_deg, not emitted
    n_points: int = 0  # points emitted
    n_dropped_zero: int = 0  # zero-range (no return) points in emitted sweeps
    n_dropped_range: int = 0  # returns outside [min_range, max_range] in emitted sweeps
    n_time_jumps: int = 0  # packet-clock jumps > 1 s that closed a sweep early
    n_capped: int = 0  # sweeps closed at max_sweep_s without an azimuth wrap (stalled / slow motor)
    return_modes: dict = field(default_factory=dict)  # packet return mode -> packet count


@dataclass
class _Piece:
    """The part of one sweep contributed by one batch of packets."""

    xyz: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    t: np.ndarray  # s since the sweep anchor
    seq_az: np.ndarray
    seq_t: np.ndarray
    n_packets: int
    n_zero: int
    n_range: int


@dataclass(frozen=True)
class _Valid:
    """The in-range returns of one decoded batch."""

    xyz: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    packet: np.ndarray
    t_s: np.ndarray  # s since the packet timestamp
    sequence: np.ndarray


class Vlp16Decoder:
    """Stream of VLP-16 packets -> sweeps (:class:`lvio.records.LidarScan`).

    ``add_packet(data, stamp)`` / ``add_packets(datas, stamps)`` return the sweeps completed;
    ``flush()`` the last, partial one. Partial sweeps (not bounded by a wrap on both sides: the
    first and last of a stream, or one closed by a clock jump) carry ``meta["partial"] = True``
    and are emitted only when they cover at least ``min_partial_deg`` of azimuth. 512-byte
    position packets are skipped and counted; any other size, or a non-VLP-16 packet, raises
    :class:`DataError` naming the packet's index in the stream (0-based, all packets counted).
    Feeding packets one by one or in batches gives identical sweeps. ``first_index``: the stream
    index of the first packet fed (a reader that seeks passes the packet's index in the file).

    ``LidarScan.meta``: n_packets, first_packet (stream index of the sweep's first packet),
    return_mode (asked), packet_return_mode (sent), product_byte, rpm (azimuth span / time span),
    coverage_deg, n_dropped (zero range: no return), n_out_of_range, n_raw (returns decoded),
    n_invalid (n_dropped + n_out_of_range), partial, starts_at_wrap, ends_at_wrap, capped (closed
    at ``max_sweep_s`` without a wrap: emitted whatever its coverage, ``notes`` says why).
    """

    def __init__(self, return_mode: ReturnMode = "strongest", min_range: float = 0.3, max_range: float = 130.0,
                 min_partial_deg: float = 36.0, topic: str = "lidar", frame_id: str = "velodyne", first_index: int = 0,
                 max_sweep_s: float = MAX_SWEEP_S):
        if return_mode not in ("strongest", "last", "dual"):
            raise DataError(f"unknown return_mode '{return_mode}'", "Vlp16Decoder", "use strongest, last or dual")
        if not 0.0 <= min_range < max_range:
            raise DataError(f"range limits {min_range}..{max_range} m are not increasing", "Vlp16Decoder",
                            "pass 0 <= min_range < max_range")
        self.return_mode: ReturnMode = return_mode
        self.min_range, self.max_range = float(min_range), float(max_range)
        self.min_partial_deg = float(min_partial_deg)
        if not max_sweep_s > 0.0:
            raise DataError(f"max_sweep_s {max_sweep_s} must be positive", "Vlp16Decoder", "the default is 0.3 s")
        self.max_sweep_s = float(max_sweep_s)
        self._sweep_t0_us: float | None = None  # first firing of the open sweep, us past the hour
        self.topic, self.frame_id = topic, frame_id
        self.stats = DecoderStats()
        self._index = int(first_index)  # stream index of the next packet (names packets in errors and meta)
        self._pieces: list[_Piece] = []
        self._anchor: tuple[float, int] | None = None  # (stamp, timestamp_us) of the open sweep
        self._starts_at_wrap = False
        self._last_az: float | None = None
        self._last_ts: int | None = None
        self._anchor_index = 0  # stream index of the open sweep's first packet
        self._queue: list[tuple[bytes, float, int]] = []  # add_packet: (payload, stamp, index) not yet decoded
        self._q_last: tuple[int, int] | None = None  # (last block azimuth, timestamp_us) of the queue
        self._pkt_mode = ""
        self._product = 0

    def decode_packet(self, data: bytes) -> Vlp16Packets:
        """Decode one packet with this decoder's return mode (see :func:`decode_packet`)."""
        return decode_packet(data, self.return_mode, self._index)

    def add_packet(self, data: bytes, stamp: float) -> list[LidarScan]:
        """Feed one UDP payload stamped ``stamp`` (s); return the sweeps it completed.

        A data packet that cannot end a sweep (no block near 360 deg, no wrap, no clock jump) is
        only queued; the queue is decoded in one vectorised batch by the packet that may end one
        (same sweeps as :meth:`add_packets`, several times cheaper per packet). A corrupt queued
        packet therefore raises when its batch is decoded, still naming its own index.
        """
        if len(data) != PACKET_SIZE:
            return self.add_packets([data], [stamp])  # position packet (counted) or a size error
        index = self._index
        self._index += 1
        words = np.frombuffer(data, "<u2", count=600)
        block_az = words[1::50]
        ts = int.from_bytes(data[1200:1204], "little")
        if (words[0::50] != BLOCK_FLAG).any() or data[1204] not in RETURN_MODES or data[1205] not in (0x21, 0x22) \
                or int(block_az.max()) >= 36000:
            decode_packet(data, self.return_mode, index)  # raises the precise error now
        pkt_mode = RETURN_MODES[data[1204]]
        if pkt_mode != "dual" and self.return_mode not in (pkt_mode, "dual"):
            decode_packet(data, self.return_mode, index)
        may_end = (int(block_az.max()) >= 34000 or len(self._queue) >= 256
                   or (self._q_last is not None and (int(block_az[0]) < self._q_last[0]
                                                     or (ts - self._q_last[1]) % HOUR_US > 1_000_000)))
        self._queue.append((data, float(stamp), index))
        self._q_last = (int(block_az[-1]), ts)
        return self._drain() if may_end else []

    def add_packets(self, packets: list[bytes] | np.ndarray, stamps: list[float] | np.ndarray) -> list[LidarScan]:
        """Feed several payloads at once (e.g. one VelodyneScan message, or a (P, 1206) uint8 array of
        data packets); return the completed sweeps."""
        if len(packets) != len(stamps):
            raise DataError(f"{len(packets)} packets but {len(stamps)} stamps", "Vlp16Decoder.add_packets")
        out = self._drain()
        index0 = self._index
        self._index += len(packets)
        if isinstance(packets, np.ndarray):
            buf = _as_stack(packets, index0)
            keep = list(range(len(buf)))
        else:
            keep = []
            for i, p in enumerate(packets):
                if len(p) == POSITION_PACKET_SIZE:
                    self.stats.n_position_packets += 1
                elif len(p) != PACKET_SIZE:
                    raise DataError(f"packet has {len(p)} bytes: neither a VLP-16 data packet ({PACKET_SIZE}) nor "
                                    f"a position packet ({POSITION_PACKET_SIZE})", _where(index0 + i),
                                    "pass UDP payloads of port 2368 (data) or 8308 (position) only")
                else:
                    keep.append(i)
            if not keep:
                return out
            buf = np.frombuffer(b"".join(packets[i] for i in keep), np.uint8).reshape(len(keep), PACKET_SIZE)
        st = np.asarray(stamps, dtype=np.float64)[keep]
        self._decode(buf, st, np.asarray(keep, dtype=np.int64) + index0, out)
        return out

    def _drain(self) -> list[LidarScan]:
        """Decode the queued packets of :meth:`add_packet` as one batch."""
        out: list[LidarScan] = []
        if self._queue:
            queue, self._queue = self._queue, []
            buf = np.frombuffer(b"".join(q[0] for q in queue), np.uint8).reshape(len(queue), PACKET_SIZE)
            self._decode(buf, np.array([q[1] for q in queue]), np.array([q[2] for q in queue], np.int64), out)
        return out

    def _decode(self, buf: np.ndarray, st: np.ndarray, idx: np.ndarray, out: list[LidarScan]) -> None:
        """Decode a (P, 1206) batch, split where the clock jumps or the mode/product bytes change."""
        ts = buf[:, 1200:1204].copy().view("<u4")[:, 0].astype(np.int64)
        prev_ts = np.concatenate([[ts[0] if self._last_ts is None else self._last_ts], ts[:-1]])
        jump = (ts - prev_ts) % HOUR_US > 1_000_000  # clock jumped before this packet
        key = buf[:, 1204].astype(np.int64) * 256 + buf[:, 1205]  # mode / product change
        split = np.flatnonzero(jump | np.concatenate([[False], key[1:] != key[:-1]]))
        edges = [0, *[int(s) for s in split if s > 0], len(buf)]
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            if jump[a]:  # azimuth continuity across a clock jump is unknown: no wrap at this packet
                self.stats.n_time_jumps += 1
                self._emit(out, ends_at_wrap=False)
                self._last_az = None
            self._assemble(decode_packets(buf[a:b], self.return_mode, idx[a:b]), st[a:b], idx[a:b], out)
        self._last_ts = int(ts[-1])
        self._q_last = (int(buf[-1, 1102]) | int(buf[-1, 1103]) << 8, self._last_ts)  # block 11 azimuth

    def flush(self) -> list[LidarScan]:
        """The sweeps still open (the last, partial one if it covers at least ``min_partial_deg``);
        resets the stream."""
        out = self._drain()
        self._emit(out, ends_at_wrap=False)
        self._last_az, self._last_ts, self._q_last = None, None, None
        return out

    # -- internals ----------------------------------------------------------------------------
    def _assemble(self, pk: Vlp16Packets, stamps: np.ndarray, idx: np.ndarray, out: list[LidarScan]) -> None:
        """Cut the batch's firing sequences at azimuth wraps and add the pieces to the sweeps."""
        n = len(pk.timestamp_us)
        self.stats.n_packets += n
        self.stats.return_modes[pk.return_mode] = self.stats.return_modes.get(pk.return_mode, 0) + n
        self._pkt_mode, self._product = pk.return_mode, pk.product
        az = pk.seq_azimuth
        prev = az[0] if self._last_az is None else self._last_az
        cuts = np.flatnonzero(az - np.concatenate([[prev], az[:-1]]) < -180.0)
        self._last_az = float(az[-1])
        bounds = [0, *cuts.tolist(), len(az)]
        # the valid returns of the whole batch, compressed once; pieces are slices of them
        d = pk.distance
        zero = d == 0
        ok = ~zero & (d >= self.min_range) & (d <= self.max_range)
        sel = np.flatnonzero(ok)
        valid = _Valid(pk.xyz[sel], pk.reflectivity[sel].astype(np.float32), pk.ring[sel], pk.packet[sel],
                       pk.t_us[sel] * 1e-6, pk.sequence[sel])
        n_zero = np.concatenate([[0], np.cumsum(zero)])
        n_ok = np.concatenate([[0], np.cumsum(ok)])
        seq_abs = pk.timestamp_us[pk.seq_packet] + pk.seq_t_us  # us past the hour of every sequence
        cap_us = self.max_sweep_s * 1e6
        for k in range(len(bounds) - 1):
            if k > 0:  # the azimuth wrapped before sequence bounds[k]
                self._emit(out, ends_at_wrap=True)
                self._starts_at_wrap = True
            s0, s1 = bounds[k], bounds[k + 1]
            while s0 < s1:  # cut where the open sweep reaches max_sweep_s (a stalled motor never wraps)
                t0 = self._sweep_t0_us if self._anchor is not None else seq_abs[s0]
                over = np.flatnonzero(np.mod(seq_abs[s0:s1] - t0, HOUR_US) >= cap_us)
                c = s0 + int(over[0]) if over.size else s1
                if c > s0:
                    a, b = np.searchsorted(pk.sequence, [s0, c])
                    nz, nk = int(n_zero[b] - n_zero[a]), int(n_ok[b] - n_ok[a])
                    self._add_piece(pk, valid, stamps, idx, s0, c, slice(*np.searchsorted(valid.sequence, [s0, c])),
                                    nz, int(b - a) - nz - nk)
                if c == s1:
                    break
                self._emit(out, ends_at_wrap=False, capped=True)
                s0 = c

    def _add_piece(self, pk: Vlp16Packets, valid: _Valid, stamps: np.ndarray, idx: np.ndarray, s0: int, s1: int,
                   pts: slice, n_zero: int, n_range: int) -> None:
        p0, p1 = int(pk.seq_packet[s0]), int(pk.seq_packet[s1 - 1])
        if self._anchor is None:
            self._anchor = (float(stamps[p0]), int(pk.timestamp_us[p0]))
            self._sweep_t0_us = float(pk.timestamp_us[p0] + pk.seq_t_us[s0])
            self._anchor_index = int(idx[p0])
        base_s = ((pk.timestamp_us - self._anchor[1]) % HOUR_US) * 1e-6  # per packet
        self._pieces.append(_Piece(
            xyz=valid.xyz[pts], intensity=valid.intensity[pts], ring=valid.ring[pts],
            t=base_s[valid.packet[pts]] + valid.t_s[pts],
            seq_az=pk.seq_azimuth[s0:s1], seq_t=base_s[pk.seq_packet[s0:s1]] + pk.seq_t_us[s0:s1] * 1e-6,
            n_packets=p1 - p0 + 1, n_zero=n_zero, n_range=n_range))

    def _emit(self, out: list[LidarScan], ends_at_wrap: bool, capped: bool = False) -> None:
        pieces, anchor, starts = self._pieces, self._anchor, self._starts_at_wrap
        self._pieces, self._anchor, self._starts_at_wrap = [], None, False
        if not pieces or anchor is None:
            return
        seq_az = np.concatenate([p.seq_az for p in pieces])
        seq_t = np.concatenate([p.seq_t for p in pieces])
        coverage = float(np.ptp(np.unwrap(seq_az, period=360.0)))
        partial = not (starts and ends_at_wrap)
        t = np.concatenate([p.t for p in pieces])
        if (partial and coverage < self.min_partial_deg and not capped) or t.size == 0:
            self.stats.n_small_dropped += 1
            return
        n_zero, n_range = sum(p.n_zero for p in pieces), sum(p.n_range for p in pieces)
        t0 = float(t[0])
        span_t = float(seq_t[-1] - seq_t[0])
        scan = LidarScan(
            stamp=anchor[0] + t0, xyz=np.concatenate([p.xyz for p in pieces]),
            intensity=np.concatenate([p.intensity for p in pieces]), ring=np.concatenate([p.ring for p in pieces]),
            t_offset=(t - t0).astype(np.float32), topic=self.topic, frame_id=self.frame_id,
            meta={"n_packets": sum(p.n_packets for p in pieces), "first_packet": self._anchor_index, "return_mode": self.return_mode,
                  "packet_return_mode": self._pkt_mode, "product_byte": self._product,
                  "rpm": coverage / span_t / 6.0 if span_t > 0 else float("nan"), "coverage_deg": coverage,
                  "n_dropped": n_zero, "n_out_of_range": n_range, "n_raw": len(t) + n_zero + n_range,
                  "n_invalid": n_zero + n_range, "partial": partial,
                  "starts_at_wrap": starts, "ends_at_wrap": ends_at_wrap, "capped": capped})
        if capped:
            scan.meta["notes"] = [f"sweep closed after {self.max_sweep_s:g} s without an azimuth wrap "
                                  f"({coverage:.1f} deg covered): motor stalled or turning below 200 rpm"]
            self.stats.n_capped += 1
        self.stats.n_sweeps += 1
        self.stats.n_points += len(scan)
        self.stats.n_dropped_zero += n_zero
        self.stats.n_dropped_range += n_range
        out.append(scan)
