"""ROS1 ``.bag`` and ROS2 (sqlite3 ``.db3`` / ``.mcap``) logs as a :class:`~lvio.datasets.base.Dataset`.

Reading goes through ``rosbags.highlevel.AnyReader`` (message definitions come from the bag;
``velodyne_msgs`` is registered as a fallback for bags without them). Sensor topics are taken
from :class:`BagTopics` or auto-detected by message type (sensor_msgs/PointCloud2,
velodyne_msgs/VelodyneScan, sensor_msgs/Imu, sensor_msgs/Image, sensor_msgs/CompressedImage).

Ordering and seeking. Bags are indexed by *receive* time; lvio orders by the *measurement*
(header) stamp, which for a LiDAR sweep is ~0.1 s earlier. Per topic the loader measures the
offset d = header stamp - bag time on the first message; ``read(start, end)`` asks the bag's
index for bag times in [start - d - window, end - d + window] (real random access) and a
reorder buffer of ``reorder_window_s`` emits measurements in stamp order. Consecutive IMU
messages are grouped into one :class:`~lvio.records.ImuBatch`. Camera frames are decoded on a
small thread pool ahead of use (OpenCV releases the GIL).

Damaged files. A message that fails to deserialize or decode is counted in :class:`BagStats`
and skipped; a damaged record makes the reader skip ahead instead of stopping. A ROS1 bag whose
index is missing or damaged (e.g. truncated while recording) is read by a sequential scan of
its chunks (:class:`Ros1Salvage`), and so is an ``.mcap`` file cut short (:class:`McapSalvage`):
every complete message before the damage is recovered. A cut sqlite3 ``.db3`` is reported.
"""

from __future__ import annotations

import heapq
import logging
import struct
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from io import BytesIO
from pathlib import Path

import numpy as np
from lvio.datasets.base import TopicInfo
from lvio.datasets.images import ImageMode, decode_compressed_image, decode_raw_image
from lvio.datasets.pointcloud2 import CloudOptions, decode_pointcloud2

from lvio.calibration import Calibration
from lvio.errors import ConfigError, DataError
from lvio.records import ImuBatch, LidarScan, Measurement, SensorKind

log = logging.getLogger(__name__)

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
VELODYNE_SCAN = "velodyne_msgs/msg/VelodyneScan"
IMU = "sensor_msgs/msg/Imu"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
KIND_OF_TYPE: dict[str, SensorKind] = {POINTCLOUD2: "lidar", VELODYNE_SCAN: "lidar", IMU: "imu",
                                       IMAGE: "camera", COMPRESSED: "camera"}
# Tie-break between several candidate topics of one kind: earlier types win.
TYPE_PREFERENCE = [POINTCLOUD2, VELODYNE_SCAN, IMU, IMAGE, COMPRESSED]

# velodyne_msgs (BSD, ros-drivers/velodyne), for bags that carry no message definitions.
VELODYNE_MSGS = {
    "velodyne_msgs/msg/VelodynePacket": "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    "velodyne_msgs/msg/VelodyneScan": "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
}


def register_velodyne(typestore) -> None:
    """Add velodyne_msgs/VelodynePacket and VelodyneScan to a rosbags typestore."""
    from rosbags.typesys import get_types_from_msg

    typs: dict = {}
    for name, text in VELODYNE_MSGS.items():
        typs.update(get_types_from_msg(text, name))
    typestore.register(typs)


@dataclass
class BagTopics:
    """Which topic feeds each sensor; None = auto-detect by message type."""

    lidar: str | None = None
    imu: str | None = None
    camera: str | None = None

    @classmethod
    def parse(cls, text: str | None) -> BagTopics:
        """From ``"lidar=/velodyne_points,imu=/imu/data"`` (the CLI's --topics)."""
        out = cls()
        for item in filter(None, (s.strip() for s in (text or "").split(","))):
            key, sep, value = item.partition("=")
            if not sep or key.strip() not in ("lidar", "imu", "camera") or not value.strip():
                raise ConfigError(f"bad topic mapping {item!r}", "--topics",
                                  "use kind=/topic with kind in lidar, imu, camera, e.g. lidar=/velodyne_points")
            setattr(out, key.strip(), value.strip())
        return out


@dataclass
class BagStats:
    """What reading saw: decode failures, measurements dropped by the reorder buffer, salvage."""

    n_messages: int = 0
    n_corrupt: int = 0
    n_late_dropped: int = 0
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # not damage, but worth a look (e.g. clocks)
    salvaged: bool = False
    salvage_note: str = ""

    def add_error(self, text: str) -> None:
        self.n_corrupt += 1
        if len(self.errors) < 20:
            self.errors.append(text)


class _ScannedLog:
    """What a salvage reader shares: an in-memory index ``(time ns, conn id, chunk no, offset)`` of
    every complete message found by a sequential scan, and the subset of AnyReader's interface
    that :class:`RosbagDataset` uses. Subclasses load chunks and cut payloads out of them."""

    path: Path
    connections: list
    typestore: object
    _index: list[tuple[int, int, int, int]]

    @property
    def start_time(self) -> int:
        return self._index[0][0] if self._index else 0

    @property
    def end_time(self) -> int:
        return self._index[-1][0] + 1 if self._index else 0

    def _load_chunk(self, no: int) -> bytes:
        raise NotImplementedError

    def _payload(self, data: bytes, off: int) -> bytes:
        raise NotImplementedError

    def _chunk(self, no: int) -> bytes:
        if getattr(self, "_cache", (None,))[0] != no:
            self._cache = (no, self._load_chunk(no))
        return self._cache[1]

    def messages(self, connections=(), start: int | None = None, stop: int | None = None):
        ids = {c.id for c in connections} if connections else {c.id for c in self.connections}
        byid = {c.id: c for c in self.connections}
        i0 = 0 if start is None else int(np.searchsorted([e[0] for e in self._index], start, side="left"))
        for t, cid, chunk_no, off in self._index[i0:]:
            if stop is not None and t >= stop:
                return
            if cid in ids:
                yield byid[cid], t, self._payload(self._chunk(chunk_no), off)

    def bag_times(self, conn) -> np.ndarray:
        return np.array([e[0] for e in self._index if e[1] == conn.id], dtype=np.int64)

    def close(self) -> None:
        self._cache = (-1, b"")


class Ros1Salvage(_ScannedLog):
    """Sequential reader for a ROS1 v2.0 bag whose index is missing or damaged.

    Scans BAGHEADER / CHUNK / CONNECTION / MSGDATA records from the start of the file (the
    format is documented at wiki.ros.org/Bags/Format/2.0), decompressing chunks (none/bz2/lz4),
    and keeps an in-memory index of every complete message, so random access still works.
    Offers the subset of AnyReader's interface that :class:`RosbagDataset` uses.
    """

    def __init__(self, path: Path):
        from rosbags.interfaces import (
            Connection,
            ConnectionExtRosbag1,
            MessageDefinition,
            MessageDefinitionFormat,
        )
        from rosbags.rosbag1.reader import Header, ReaderError, RecordType, decompressors
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
        from rosbags.typesys.msg import normalize_msgtype

        self.path = path
        self.note = ""
        self.typestore = get_typestore(Stores.EMPTY)
        self._chunks: list[tuple[int, int, str]] = []  # (data pos, available size, compression)
        self._index: list[tuple[int, int, int, int]] = []  # (time ns, conn id, chunk no, offset)
        conns: dict[int, Connection] = {}
        typs: dict = {}
        size = path.stat().st_size
        with path.open("rb") as f:
            if f.read(13) != b"#ROSBAG V2.0\n":
                raise DataError("not a ROS1 bag (missing '#ROSBAG V2.0' magic)", str(path),
                                "give a ROS1 .bag, a ROS2 bag folder, an EuRoC folder or a .pcap")
            pos = 13
            while pos < size:
                try:
                    f.seek(pos)
                    header = Header.read(f)
                    dlen = struct.unpack("<L", f.read(4))[0]
                    op = header.get_uint8("op")
                    dpos = f.tell()
                except (ReaderError, struct.error) as exc:
                    self.note = f"record at byte {pos} of {size} unreadable ({exc}); stopped there"
                    break
                avail = min(dlen, size - dpos)
                if op == RecordType.CHUNK:
                    comp = header.get_string("compression")
                    if avail < dlen and comp != "none":
                        self.note = f"compressed chunk at byte {pos} is truncated ({avail} of {dlen} bytes)"
                        break
                    f.seek(dpos)
                    data = decompressors[comp](f.read(avail))
                    self._chunks.append((dpos, avail, comp))
                    self._scan_chunk(data, len(self._chunks) - 1, conns, Header, RecordType)
                    if avail < dlen:
                        self.note = f"last chunk truncated at byte {size} (chunk needs {dpos + dlen})"
                        break
                elif op == RecordType.CONNECTION:
                    self._add_conn(header, f.read(avail), conns)
                pos = dpos + dlen
        for c in conns.values():
            if c.msgdef.data:
                typs.update(get_types_from_msg(c.msgdef.data, normalize_msgtype(c.msgtype)))
        self.typestore.register(typs)
        counts: dict[int, int] = {}
        for _, cid, _, _ in self._index:
            counts[cid] = counts.get(cid, 0) + 1
        self.connections = [
            Connection(c.id, c.topic, normalize_msgtype(c.msgtype), MessageDefinition(MessageDefinitionFormat.MSG,
                       c.msgdef.data), c.digest, counts.get(c.id, 0), ConnectionExtRosbag1(None, None), self)
            for c in conns.values()
        ]
        self._index.sort()
        self._Header = Header
        self._decompressors = decompressors
        self._cache: tuple[int, bytes] = (-1, b"")

    def _add_conn(self, header, data: bytes, conns: dict) -> None:
        from rosbags.interfaces import (
            Connection,
            ConnectionExtRosbag1,
            MessageDefinition,
            MessageDefinitionFormat,
        )

        cid = header.get_uint32("conn")
        if cid in conns:
            return
        hdr = self._parse_fields(data)
        conns[cid] = Connection(cid, header.get_string("topic"), hdr.get("type", ""),
                                MessageDefinition(MessageDefinitionFormat.MSG, hdr.get("message_definition", "")),
                                hdr.get("md5sum", ""), 0, ConnectionExtRosbag1(None, None), self)

    @staticmethod
    def _parse_fields(data: bytes) -> dict[str, str]:
        out, pos = {}, 0
        while pos + 4 <= len(data):
            n = struct.unpack_from("<L", data, pos)[0]
            name, _, value = data[pos + 4: pos + 4 + n].partition(b"=")
            out[name.decode(errors="replace")] = value.decode(errors="replace")
            pos += 4 + n
        return out

    def _scan_chunk(self, data: bytes, chunk_no: int, conns: dict, Header, RecordType) -> None:
        bio = BytesIO(data)
        pos = 0
        while pos < len(data):
            try:
                bio.seek(pos)
                header = Header.read(bio)
                dlen = struct.unpack("<L", bio.read(4))[0]
            except Exception:  # noqa: BLE001 - a torn record at the end of a truncated chunk
                return
            dpos = bio.tell()
            if dpos + dlen > len(data):
                return
            op = header.get_uint8("op")
            if op == RecordType.CONNECTION:
                self._add_conn(header, data[dpos: dpos + dlen], conns)
            elif op == RecordType.MSGDATA:
                self._index.append((header.get_time("time"), header.get_uint32("conn"), chunk_no, pos))
            pos = dpos + dlen

    def _load_chunk(self, no: int) -> bytes:
        dpos, avail, comp = self._chunks[no]
        with self.path.open("rb") as f:
            f.seek(dpos)
            return self._decompressors[comp](f.read(avail))

    def _payload(self, data: bytes, off: int) -> bytes:
        bio = BytesIO(data)
        bio.seek(off)
        self._Header.read(bio)
        n = struct.unpack("<L", bio.read(4))[0]
        return bio.read(n)

    def deserialize(self, raw: bytes, msgtype: str):
        return self.typestore.deserialize_ros1(raw, msgtype)


class McapSalvage(_ScannedLog):
    """Sequential reader for a ROS2 ``.mcap`` file cut short (no summary, no footer).

    Scans Schema (0x03), Channel (0x04), Message (0x05) and Chunk (0x06) records from the start
    (mcap.dev/spec), decompressing chunks with rosbags' own decompressors, and keeps every
    complete message. Message definitions come from the schemas (ros2msg / ros2idl).
    """

    def __init__(self, path: Path, message_compression: str = ""):
        from rosbags.interfaces import Connection, ConnectionExtRosbag2
        from rosbags.rosbag2.storage_mcap import DECOMPRESSORS, Schema, get_msgdef
        from rosbags.typesys import Stores, get_typestore

        self.path, self.note = path, ""
        self._decompress = DECOMPRESSORS
        if message_compression not in ("", "zstd"):
            raise DataError(f"message compression {message_compression!r} is not supported", str(path))
        self._zstd = message_compression == "zstd"  # metadata.yaml compression_mode: message
        self._chunks: list[tuple[int, int, str, int]] = []  # (records pos, size, compression, raw size)
        self._index = []
        schemas: dict[int, Schema] = {}
        channels: dict[int, tuple[str, int]] = {}  # id -> (topic, schema id)
        size = path.stat().st_size
        with path.open("rb") as f:
            if f.read(8) != b"\x89MCAP0\r\n":
                raise DataError("not an mcap file (bad magic)", str(path), "give a complete ROS2 bag folder")
            pos = 8
            while pos + 9 <= size:
                f.seek(pos)
                op, n = struct.unpack("<BQ", f.read(9))
                cut = pos + 9 + n > size
                if cut and op != 0x06:
                    self.note = f"record at byte {pos} needs {n} bytes, the file ends at {size}: stopped there"
                    break
                if op == 0x06:
                    head = f.read(32)
                    clen = struct.unpack_from("<I", head, 28)[0] if len(head) == 32 else 0
                    comp = f.read(clen).decode(errors="replace")
                    tail = f.read(8)
                    if len(tail) < 8 or (cut and comp != ""):
                        self.note = f"compressed chunk at byte {pos} is cut short by the end of the file"
                        break
                    (rlen,) = struct.unpack("<Q", tail)
                    rpos = f.tell()
                    raw_size = struct.unpack_from("<Q", head, 16)[0]
                    if cut:  # an uncompressed chunk: its complete leading records are still good
                        rlen = raw_size = size - rpos
                        self.note = f"last chunk cut at byte {size}; its complete messages are kept"
                    self._chunks.append((rpos, rlen, comp, raw_size))
                    self._scan(self._load_chunk(len(self._chunks) - 1), len(self._chunks) - 1, schemas, channels)
                    if cut:
                        break
                elif op in (0x03, 0x04, 0x05):
                    self._scan(bytes([op]) + struct.pack("<Q", n) + f.read(n), -1, schemas, channels, base=pos)
                elif op == 0x02:  # footer: the file was complete after all
                    break
                pos += 9 + n
        store = get_typestore(Stores.ROS2_HUMBLE)
        register_velodyne(store)
        self.typestore = store
        counts: dict[int, int] = {}
        for _, cid, _, _ in self._index:
            counts[cid] = counts.get(cid, 0) + 1
        self.connections = []
        for cid, (topic, sid) in channels.items():
            sch = schemas.get(sid)
            if sch is None:
                continue
            try:
                _register_msgdef(store, sch.name, get_msgdef(sch))
            except Exception as exc:  # noqa: BLE001 - keep the other topics readable
                self.note += f"; schema {sch.name} unusable ({exc})"
                continue
            self.connections.append(Connection(cid, topic, sch.name, get_msgdef(sch), "", counts.get(cid, 0),
                                               ConnectionExtRosbag2("cdr", []), self))
        self._index.sort()

    def _scan(self, data: bytes, chunk_no: int, schemas: dict, channels: dict, base: int = 0) -> None:
        from rosbags.rosbag2.storage_mcap import Schema

        pos = 0
        while pos + 9 <= len(data):
            op, n = struct.unpack_from("<BQ", data, pos)
            body = pos + 9
            if body + n > len(data):
                return
            if op == 0x03:
                sid, = struct.unpack_from("<H", data, body)
                name, q = _mcap_str(data, body + 2)
                enc, q = _mcap_str(data, q)
                text, _ = _mcap_str(data, q)
                schemas[sid] = Schema(sid, name, enc, text)
            elif op == 0x04:
                cid, sid = struct.unpack_from("<HH", data, body)
                topic, _ = _mcap_str(data, body + 4)
                channels[cid] = (topic, sid)
            elif op == 0x05:
                cid, _, t = struct.unpack_from("<HIQ", data, body)
                self._index.append((t, cid, chunk_no, base + pos))
            pos = body + n

    def _load_chunk(self, no: int) -> bytes:
        if no < 0:  # messages outside chunks: payloads are read from the file itself
            return b""
        rpos, rlen, comp, raw_size = self._chunks[no]
        with self.path.open("rb") as f:
            f.seek(rpos)
            return self._decompress[comp](f.read(rlen), raw_size)

    def _payload(self, data: bytes, off: int) -> bytes:
        if not data:  # a message record outside any chunk: read it from the file
            with self.path.open("rb") as f:
                f.seek(off)
                data, off = f.read(9), 0
                data += f.read(struct.unpack_from("<Q", data, 1)[0])
        (n,) = struct.unpack_from("<Q", data, off + 1)
        raw = data[off + 9 + 22: off + 9 + n]
        return self._decompress["zstd"](raw, 0) if self._zstd else raw

    def deserialize(self, raw: bytes, msgtype: str):
        return self.typestore.deserialize_cdr(raw, msgtype)


def _mcap_str(data: bytes, pos: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", data, pos)
    return data[pos + 4: pos + 4 + n].decode(), pos + 4 + n


def _message_compression(folder: Path) -> str:
    """'zstd' when a ROS2 bag's metadata.yaml says messages are compressed one by one, else ''."""
    import yaml

    try:
        meta = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except Exception:  # noqa: BLE001 - no usable metadata: assume uncompressed messages
        return ""
    if str(meta.get("compression_mode", "")).lower() == "message":
        return str(meta.get("compression_format", "") or "")
    return ""


def _register_msgdef(store, msgtype: str, msgdef) -> None:
    """Register a connection's message definition (MSG or IDL text) in a typestore, as AnyReader does."""
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    if msgdef.format == MessageDefinitionFormat.MSG:
        store.register(get_types_from_msg(msgdef.data, msgtype))
    elif msgdef.format == MessageDefinitionFormat.IDL:
        sep = "=" * 80 + "\n"
        parts = msgdef.data.split(sep)[1:] if msgdef.data.startswith(f"{sep}IDL: ") else [None, msgdef.data]
        typs: dict = {}
        for part in parts:
            if part is None:
                continue
            text = part.split("\n", 1)[1] if part.startswith("IDL: ") else part
            typs.update(get_types_from_idl(text))
        store.register(typs)


def _open_reader(path: Path, stats: BagStats):
    """An open AnyReader, or a salvage reader (:class:`Ros1Salvage`, :class:`McapSalvage`) for a
    ROS1 bag whose index is damaged or an mcap file cut short."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    is_ros1 = path.suffix == ".bag"
    default = get_typestore(Stores.ROS1_NOETIC if is_ros1 else Stores.ROS2_HUMBLE)
    register_velodyne(default)
    try:
        reader = AnyReader([path], default_typestore=default)
        reader.open()
        if VELODYNE_SCAN not in reader.typestore.fielddefs and any(
                c.msgtype == VELODYNE_SCAN for c in reader.connections):
            register_velodyne(reader.typestore)
        return reader
    except Exception as exc:  # noqa: BLE001 - rosbags raises many types for a damaged file
        mcaps = sorted(path.glob("*.mcap")) if path.is_dir() else []
        if not is_ros1 and len(mcaps) != 1:
            raise DataError(f"cannot open ROS2 bag ({exc.__class__.__name__}: {exc})", str(path),
                            "check the folder holds metadata.yaml and a complete .db3/.mcap file") from None
        salvage = Ros1Salvage(path) if is_ros1 else McapSalvage(mcaps[0], _message_compression(path))
        if not salvage._index:
            raise DataError(f"bag unreadable ({exc}); no complete message found"
                            + (f": {salvage.note}" if salvage.note else ""), str(path),
                            "the file is truncated or not a bag; re-record (ROS1: try 'rosbag reindex')") from None
        stats.salvaged = True
        stats.salvage_note = f"index unreadable ({exc}); recovered {len(salvage._index)} messages by scanning" + (
            f"; {salvage.note}" if salvage.note else "")
        log.warning("%s: %s", path, stats.salvage_note)
        return salvage


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


@dataclass
class _Stream:
    """One selected sensor topic."""

    kind: SensorKind
    topic: str
    msgtype: str
    conns: list
    count: int
    d: float = 0.0  # header stamp - bag time (s), from the first message
    t_first: float = float("nan")
    t_last: float = float("nan")


class RosbagDataset:
    """A ROS1 or ROS2 bag as an lvio Dataset (see the module docstring).

    ``imu_batch_max``: IMU samples per ImuBatch at most; ``reorder_window_s``: how far header
    stamps may lag bag times; ``image_mode``: ``unchanged`` / ``gray`` / ``color``;
    ``decode_threads``: image decoding threads (0 = decode inline).
    """

    def __init__(self, path: str | Path, topics: BagTopics | None = None, *, imu_batch_max: int = 200,
                 reorder_window_s: float = 1.0, image_mode: ImageMode = "unchanged", decode_threads: int = 2,
                 cloud_options: CloudOptions | None = None, velodyne_return_mode: str = "strongest"):
        self.path = Path(path)
        if not self.path.exists():
            raise DataError("bag not found", str(self.path), "check the path")
        self.name = self.path.stem if self.path.is_file() else self.path.name
        self.stats = BagStats()
        self.imu_batch_max = int(imu_batch_max)
        self.reorder_window_s = float(reorder_window_s)
        self.image_mode: ImageMode = image_mode
        self.decode_threads = int(decode_threads)
        self.cloud_options = cloud_options or CloudOptions()
        self.velodyne_return_mode = velodyne_return_mode
        self._reader = _open_reader(self.path, self.stats)
        self._is_ros1 = self.path.suffix == ".bag"
        self.bag_topics: dict[str, tuple[str, int]] = {}  # every topic: (msgtype, count)
        for c in self._reader.connections:
            mt, n = self.bag_topics.get(c.topic, (c.msgtype, 0))
            self.bag_topics[c.topic] = (mt, n + int(c.msgcount))
        self._streams = self._select(topics or BagTopics())
        for s in self._streams.values():
            self._probe(s)
        ds = [s.d for s in self._streams.values() if np.isfinite(s.t_first)]
        self.clock_spread_s = float(max(ds) - min(ds)) if ds else 0.0
        if self.clock_spread_s > 10.0:
            note = (f"header stamps of the sensor topics differ from the bag's receive times by offsets "
                    f"{self.clock_spread_s:.1f} s apart: the sensors use different clocks, so stamp order "
                    f"across them is meaningless (and the reorder buffer holds the whole gap)")
            self.stats.warnings.append(note)
            log.warning("%s: %s", self.path.name, note)

    # --- topic selection ---------------------------------------------------------------------
    def _select(self, want: BagTopics) -> dict[SensorKind, _Stream]:
        streams: dict[SensorKind, _Stream] = {}
        for kind in ("lidar", "imu", "camera"):
            name = getattr(want, kind)
            if name is not None:
                if name not in self.bag_topics:
                    raise ConfigError(f"topic {name!r} for {kind} is not in the bag", str(self.path),
                                      f"topics: {sorted(self.bag_topics)}")
                mt = self.bag_topics[name][0]
                if KIND_OF_TYPE.get(mt) != kind:
                    raise ConfigError(f"topic {name!r} has type {mt}, which is not a {kind} message", str(self.path),
                                      f"{kind} types: {[t for t, k in KIND_OF_TYPE.items() if k == kind]}")
            else:
                cands = [(t, mt, n) for t, (mt, n) in self.bag_topics.items() if KIND_OF_TYPE.get(mt) == kind]
                if not cands:
                    continue
                cands.sort(key=lambda c: (-c[2], TYPE_PREFERENCE.index(c[1]), c[0]))
                name = cands[0][0]
                if len(cands) > 1:
                    log.info("%s: %d %s topics, using %s (most messages); choose with --topics %s=...",
                             self.path.name, len(cands), kind, name, kind)
            mt, n = self.bag_topics[name]
            conns = [c for c in self._reader.connections if c.topic == name]
            streams[kind] = _Stream(kind, name, mt, conns, n)
        return streams

    def _messages(self, conns, start: int | None = None, stop: int | None = None):
        """The reader's messages, surviving damaged records: on a read error the position is
        recorded, the reader restarts just after the last good message and steps forward
        (1 us, x8 each failure) until it reads again; the skipped span is counted."""
        t_last = start
        step = 1_000
        end = self._reader.end_time
        while True:
            try:
                for item in self._reader.messages(conns, start=t_last, stop=stop):
                    step = 1_000
                    t_last = item[1] + 1
                    yield item
                return
            except Exception as exc:  # noqa: BLE001 - rosbags raises ReaderError/struct/zlib errors
                base = t_last if t_last is not None else self._reader.start_time
                self.stats.add_error(f"unreadable record after t={base * 1e-9:.3f} s "
                                     f"({exc.__class__.__name__}: {exc}); skipping ahead")
                t_last = base + step
                step *= 8
                if t_last >= end or (stop is not None and t_last >= stop):
                    return

    def _deserialize(self, raw, msgtype: str):
        return self._reader.deserialize(raw, msgtype)

    def _measurement_stamp(self, s: _Stream, msg) -> float:
        if s.msgtype == VELODYNE_SCAN:
            p = msg.packets[0] if len(msg.packets) else None
            return p.stamp.sec + p.stamp.nanosec * 1e-9 if p is not None else _stamp(msg)
        if s.msgtype == POINTCLOUD2:
            return decode_pointcloud2(msg, s.topic, self.cloud_options).stamp
        return _stamp(msg)

    def _probe(self, s: _Stream) -> None:
        """First/last measurement stamps and the header-minus-bag-time offset of a stream."""
        first = self._first_valid(self._messages(s.conns), s)
        if first is None:
            return
        s.t_first, s.d = first[0], first[0] - first[1]
        end_ns = self._reader.end_time
        w = 2_000_000_000
        last = None
        while last is None:
            lo = max(end_ns - w, self._reader.start_time)
            for item in self._messages(s.conns, start=lo):
                try:
                    last = (self._measurement_stamp(s, self._deserialize(item[2], s.msgtype)), item[1])
                except Exception:  # noqa: BLE001 - counted by read(); a probe only needs a good one
                    continue
            if lo <= self._reader.start_time:
                break
            w *= 4
        s.t_last = last[0] if last else s.t_first

    def _first_valid(self, it, s: _Stream):
        for k, (_, t_ns, raw) in enumerate(it):
            try:
                return self._measurement_stamp(s, self._deserialize(raw, s.msgtype)), t_ns * 1e-9
            except Exception:  # noqa: BLE001
                if k > 100:
                    return None
        return None

    # --- Dataset protocol --------------------------------------------------------------------
    @property
    def sensors(self) -> set[SensorKind]:
        return set(self._streams)

    @property
    def time_range(self) -> tuple[float, float]:
        firsts = [s.t_first for s in self._streams.values() if np.isfinite(s.t_first)]
        lasts = [s.t_last for s in self._streams.values() if np.isfinite(s.t_last)]
        if not firsts:
            return (self._reader.start_time * 1e-9, self._reader.end_time * 1e-9)
        return (min(firsts), max(lasts))

    @property
    def calibration(self) -> Calibration | None:
        return None

    def topics(self) -> dict[str, TopicInfo]:
        return {s.topic: TopicInfo(s.topic, s.kind, s.msgtype, s.count, s.t_first, s.t_last,
                                   {"header_minus_bag_time_s": s.d}) for s in self._streams.values()}

    def stream_topic(self, kind: SensorKind) -> str | None:
        s = self._streams.get(kind)
        return s.topic if s else None

    def bag_times(self, topic: str) -> np.ndarray:
        """Receive times (s) of every message of a topic, read from the index (no decoding)."""
        conns = [c for c in self._reader.connections if c.topic == topic]
        if hasattr(self._reader, "bag_times"):
            t = np.concatenate([self._reader.bag_times(c) for c in conns]) if conns else np.zeros(0, np.int64)
        elif self._is_ros1 and all(hasattr(c.owner, "indexes") for c in conns):  # rosbags' ROS1 index
            t = np.array([e.time for c in conns for e in c.owner.indexes[c.id]], dtype=np.int64)
        else:
            t = np.fromiter((t for _, t, _ in self._messages(conns)), dtype=np.int64)
        return np.sort(t) * 1e-9

    def raw_messages(self, topic: str, start: float | None = None, end: float | None = None):
        """(bag time s, deserialized message) of one topic; undecodable messages are counted and skipped."""
        conns = [c for c in self._reader.connections if c.topic == topic]
        msgtype = self.bag_topics[topic][0]
        for _, t_ns, raw in self._messages(conns, start=None if start is None else int(start * 1e9),
                                                  stop=None if end is None else int(end * 1e9)):
            try:
                yield t_ns * 1e-9, self._deserialize(raw, msgtype)
            except Exception as exc:  # noqa: BLE001
                self.stats.add_error(f"{topic} @ {t_ns * 1e-9:.3f}: {exc.__class__.__name__}: {exc}")

    def __iter__(self) -> Iterator[Measurement]:
        return self.read()

    def read(self, start: float | None = None, end: float | None = None,
             kinds: Iterable[SensorKind] | None = None) -> Iterator[Measurement]:
        """Time-ordered measurements with start <= stamp < end (see the module docstring)."""
        want = set(kinds) if kinds is not None else set(self._streams)
        streams = [s for k, s in self._streams.items() if k in want]
        if not streams:
            return iter(())
        return self._read(streams, start, end)

    def _read(self, streams: list[_Stream], start: float | None, end: float | None) -> Iterator[Measurement]:
        by_conn = {id(c): s for s in streams for c in s.conns}
        conns = [c for s in streams for c in s.conns]
        w = self.reorder_window_s
        d_min = min(s.d for s in streams)
        d_max = max(s.d for s in streams)
        start_ns = None if start is None else int((start - d_max - w) * 1e9)
        stop_ns = None if end is None else int((end - d_min + w) * 1e9)
        lo = -np.inf if start is None else start
        hi = np.inf if end is None else end
        decoders: dict[str, object] = {}
        pool = ThreadPoolExecutor(self.decode_threads) if self.decode_threads > 0 else None
        heap: list = []
        seq = 0
        emitted_until = -np.inf
        imu_buf: list[tuple] = []
        imu_topic = next((s.topic for s in streams if s.kind == "imu"), "imu")

        def flush_imu():
            if not imu_buf:
                return None
            a = np.asarray(imu_buf, dtype=np.float64)
            imu_buf.clear()
            return ImuBatch(a[:, 0].copy(), a[:, 1:4].copy(), a[:, 4:7].copy(), imu_topic)

        def emit(item):
            kind, payload = item[2], item[3]
            if kind == "imu":
                imu_buf.append(payload)
                if len(imu_buf) >= self.imu_batch_max:
                    yield flush_imu()
                return
            b = flush_imu()
            if b is not None:
                yield b
            if isinstance(payload, Future):
                try:
                    payload = payload.result()
                except Exception as exc:  # noqa: BLE001 - a corrupt frame is counted, the log goes on
                    self.stats.add_error(f"camera frame @ {item[0]:.3f}: {exc}")
                    return
            yield payload

        try:
            for conn, t_ns, raw in self._messages(conns, start=start_ns, stop=stop_ns):
                s = by_conn[id(conn)]
                self.stats.n_messages += 1
                try:
                    items = self._decode(s, self._deserialize(raw, s.msgtype), decoders)
                except Exception as exc:  # noqa: BLE001 - counted, reported by `lvio info`
                    self.stats.add_error(f"{s.topic} @ {t_ns * 1e-9:.3f}: {exc.__class__.__name__}: {exc}")
                    continue
                for stamp, kind, payload in items:
                    if not (lo <= stamp < hi):
                        continue
                    if stamp < emitted_until:
                        self.stats.n_late_dropped += 1
                        continue
                    if kind == "camera":
                        fn, msg, topic = payload
                        if pool is not None:
                            payload = pool.submit(fn, msg, topic, self.image_mode)
                        else:
                            try:
                                payload = fn(msg, topic, self.image_mode)
                            except Exception as exc:  # noqa: BLE001 - a corrupt frame is counted
                                self.stats.add_error(f"{topic} @ {stamp:.3f}: {exc}")
                                continue
                    heapq.heappush(heap, (stamp, seq, kind, payload))
                    seq += 1
                horizon = t_ns * 1e-9 + d_min - w
                while heap and heap[0][0] < horizon:
                    item = heapq.heappop(heap)
                    emitted_until = item[0]
                    yield from emit(item)
            for topic, dec in decoders.items():
                for scan in dec.flush():
                    if lo <= scan.stamp < hi and scan.stamp >= emitted_until:
                        heapq.heappush(heap, (scan.stamp, seq, "lidar", replace(scan, topic=topic)))
                        seq += 1
            while heap:
                item = heapq.heappop(heap)
                yield from emit(item)
            b = flush_imu()
            if b is not None:
                yield b
        finally:
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)

    def _decode(self, s: _Stream, msg, decoders: dict) -> list[tuple]:
        if s.kind == "imu":
            w, a = msg.angular_velocity, msg.linear_acceleration
            return [(_stamp(msg), "imu", (_stamp(msg), w.x, w.y, w.z, a.x, a.y, a.z))]
        if s.msgtype == POINTCLOUD2:
            scan = decode_pointcloud2(msg, s.topic, self.cloud_options)
            return [(scan.stamp, "lidar", scan)]
        if s.msgtype == VELODYNE_SCAN:
            dec = decoders.get(s.topic)
            if dec is None:
                from lvio.datasets.velodyne import Vlp16Decoder

                dec = decoders[s.topic] = Vlp16Decoder(return_mode=self.velodyne_return_mode)
            datas = [bytes(p.data) for p in msg.packets]
            stamps = [p.stamp.sec + p.stamp.nanosec * 1e-9 for p in msg.packets]
            out: list[LidarScan] = []
            if hasattr(dec, "add_packets"):  # batched decoding of the whole message
                out = dec.add_packets(datas, stamps)
            else:
                for data, t in zip(datas, stamps, strict=True):
                    out += dec.add_packet(data, t)
            return [(sc.stamp, "lidar", replace(sc, topic=s.topic, frame_id=str(msg.header.frame_id)))
                    for sc in out]
        fn = decode_compressed_image if s.msgtype == COMPRESSED else decode_raw_image
        return [(_stamp(msg), "camera", (fn, msg, s.topic))]  # decoded by _read once inside [start, end)

    def close(self) -> None:
        try:
            self._reader.close()
        except Exception:  # noqa: BLE001 - closing twice or a salvage reader
            pass

    def __enter__(self) -> RosbagDataset:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


__all__ = ["BagStats", "BagTopics", "Ros1Salvage", "RosbagDataset", "register_velodyne"]
