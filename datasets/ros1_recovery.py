"""Recovering the readable messages of a ROS1 ``.bag`` whose index is missing or damaged."""

from __future__ import annotations

import struct
from io import BytesIO
from pathlib import Path

from lvio.datasets.scanned_log import ScannedLog

from lvio.errors import DataError


class Ros1Salvage(ScannedLog):
    """Sequential reader for a ROS1 v2.0 bag whose index is missing or damaged.

    Scans BAGHEADER / CHUNK / CONNECTION / MSGDATA records from the start of the file (the
    format is documented at wiki.ros.org/Bags/Format/2.0), decompressing chunks (none/bz2/lz4),
    and keeps an in-memory index of every complete message, so random access still works.
    Offers the subset of AnyReader's interface that :class:`~lvio.datasets.rosbag.RosbagDataset` uses.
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

