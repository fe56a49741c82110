"""Reading a ROS1 ``.bag``'s messages through its index without copying their bytes.

rosbags' ROS1 reader copies every chunk into a ``BytesIO``, copies every message out of it and
parses every record header into a dict (8.2-8.7 ms CPU per second of ``lvio bench io``'s VLP-16 +
200 Hz IMU + 30 Hz JPEG log on this 2-core machine, against 0.61-0.65 ms here). :class:`Ros1IndexedMessages` keeps rosbags' index (``Reader.indexes``,
``Reader.chunks``) but serves each message as a ``memoryview`` slice of its chunk: uncompressed
chunks are slices of a read-only ``mmap`` of the file, bz2/lz4 chunks are decompressed once into
bytes. rosbags' deserializer accepts memoryviews and returns ``uint8[]`` fields as numpy views,
so a CompressedImage payload reaches the JPEG decoder without a copy.

Record layout (wiki.ros.org/Bags/Format/2.0): uint32 header length, header fields (uint32 length,
``name=value``), uint32 data length, data. Index entries point at MSGDATA records (op 2); CONNECTION
records (op 7) met on the way are skipped, like rosbags does, and the record's ``conn`` must be
the entry's connection. Message order and seeking are rosbags' (``Reader.messages``): by receive
time, ties in the order the connections are given, ``start <= time < stop``.

Damage. A chunk that does not decompress or a record that does not parse makes exactly its
messages unreadable: ``messages(..., on_error=...)`` reports each one and goes on with the next
index entry. (rosbags' reader stops at the first; :meth:`lvio.datasets.rosbag.RosbagDataset._messages`
then has to guess by receive time where to resume, and chunks overlap in time.)

A mapped file that is truncated by another process while being read raises SIGBUS; bags are
read after recording ends (a bag still being written has no index and takes the recovery path).
"""

from __future__ import annotations

import mmap
import struct
from collections.abc import Callable, Iterator, Sequence

import numpy as np

_U32 = struct.Struct("<I")
OP_MSGDATA = 2
_BLOCK = 4096


class Ros1IndexedMessages:
    """``messages(connections, start, stop)`` like rosbags' ROS1 ``Reader.messages``, yielding
    ``(connection, time ns, memoryview)``; ``reader`` is an open ``rosbags.rosbag1.Reader``."""

    def __init__(self, reader):
        from rosbags.rosbag1.reader import decompressors

        self._plain = decompressors["none"]  # the identity: an uncompressed chunk
        self._reader = reader
        self._file = open(reader.path, "rb", buffering=0)  # noqa: SIM115 - closed in close()
        self._mmap = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ) if reader.path.stat().st_size else None
        self._index: dict[int, np.ndarray] = {}  # conn id -> (n, 3) int64 time, chunk pos, offset
        self._chunk: tuple[int, memoryview | None] = (-1, None)
        self._merged_cache: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        self._bad_chunks: dict[int, str] = {}  # chunk pos -> why it cannot be read

    def _entries(self, cid: int) -> np.ndarray:
        e = self._index.get(cid)
        if e is None:
            rows = self._reader.indexes[cid]
            e = self._index[cid] = np.array(rows, dtype=np.int64).reshape(len(rows), 3)
        return e

    def _load(self, pos: int) -> memoryview:
        """The decompressed data of the chunk whose record starts at ``pos``. A chunk that cannot be
        read raises ValueError, and again at once for its later messages (no second decompression)."""
        if self._chunk[0] != pos:
            self._chunk = (-1, None)  # a failed load must not leave the previous chunk in place
            if pos in self._bad_chunks:
                raise ValueError(self._bad_chunks[pos])
            c = self._reader.chunks[pos]
            end = c.datapos + c.datasize
            try:
                if self._mmap is not None and c.decompressor is self._plain and end <= len(self._mmap):
                    data = memoryview(self._mmap)[c.datapos:end]  # 'none': no decompression, no copy
                else:
                    self._file.seek(c.datapos)
                    raw = self._file.read(c.datasize)
                    if len(raw) != c.datasize:
                        raise ValueError(f"got {len(raw)} of {c.datasize} bytes")
                    data = memoryview(c.decompressor(raw))
            except Exception as exc:  # noqa: BLE001 - lz4 / bz2 raise their own types
                self._bad_chunks[pos] = f"chunk at byte {pos} unreadable ({exc.__class__.__name__}: {exc})"
                raise ValueError(self._bad_chunks[pos]) from None
            self._chunk = (pos, data)
        return self._chunk[1]

    @staticmethod
    def _record(buf: memoryview, pos: int, conn_id: int) -> memoryview:
        """The data of the MSGDATA record at chunk offset ``pos`` (CONNECTION records before it
        skipped), which must belong to connection ``conn_id`` (rosbags takes the connection from
        this header too). A record that does not parse raises ValueError naming the offset."""
        n = len(buf)
        while True:
            if pos + 4 > n:
                raise ValueError(f"record at chunk offset {pos} starts past the chunk's end ({n} bytes)")
            hlen = _U32.unpack_from(buf, pos)[0]
            hpos, pos = pos + 4, pos + 4 + hlen
            if pos + 4 > n:
                raise ValueError(f"record header at chunk offset {hpos - 4} claims {hlen} bytes, past the chunk's end")
            dlen = _U32.unpack_from(buf, pos)[0]
            op = conn = -1
            while hpos < pos:  # header fields: uint32 length, b"name=value"
                flen = _U32.unpack_from(buf, hpos)[0]
                if hpos + 4 + flen > pos:
                    raise ValueError(f"record header field at chunk offset {hpos} runs past its header")
                name = bytes(buf[hpos + 4:hpos + 9])
                if flen == 4 and name[:3] == b"op=":
                    op = name[3]
                elif flen == 9 and name == b"conn=":
                    conn = _U32.unpack_from(buf, hpos + 9)[0]
                hpos += 4 + flen
            if op == OP_MSGDATA:
                if conn != conn_id:
                    raise ValueError(f"index entry for connection {conn_id} points at a message of connection {conn}")
                if pos + 4 + dlen > n:
                    raise ValueError(f"message record runs past its chunk ({pos + 4 + dlen} > {n} bytes)")
                return buf[pos + 4:pos + 4 + dlen]
            if op == -1:
                raise ValueError(f"record header before chunk offset {pos} has no op field")
            pos += 4 + dlen  # a CONNECTION record (or other) before the message: skip it

    def _merged(self, conns: list) -> tuple[np.ndarray, np.ndarray]:
        """Index entries of ``conns`` in rosbags' order, cached per connection set. rosbags compares
        its ``IndexData`` by time only, sorts each connection's entries stably and ``heapq.merge``-s
        them: by receive time, ties in the order the connections are given, then in index order."""
        key = tuple(c.id for c in conns)
        got = self._merged_cache.get(key)
        if got is None:
            entries = [self._entries(c.id) for c in conns]
            e = np.concatenate(entries)
            which = np.repeat(np.arange(len(conns)), [len(x) for x in entries])
            order = np.argsort(e[:, 0], kind="stable")
            got = self._merged_cache[key] = (e[order], which[order])
        return got

    def messages(self, connections: Sequence = (), start: int | None = None, stop: int | None = None,
                 on_error: Callable[[object, int, Exception], None] | None = None,
                 ) -> Iterator[tuple[object, int, memoryview]]:
        """rosbags' ``Reader.messages``: ``(connection, time ns, raw)`` with ``start <= time < stop``.
        A message that cannot be read raises ValueError, or, given ``on_error``, is reported as
        ``on_error(connection, time ns, exc)`` and skipped: every readable message still comes."""
        conns = list(connections) or list(self._reader.connections)
        if not conns:
            return
        e, which = self._merged(conns)
        i0 = 0 if start is None else int(np.searchsorted(e[:, 0], start, side="left"))
        i1 = len(e) if stop is None else int(np.searchsorted(e[:, 0], stop, side="left"))
        for b in range(i0, i1, _BLOCK):  # Python ints a block at a time: an hour-long bag has ~1e6 entries
            b1 = min(b + _BLOCK, i1)
            for (t, chunk_pos, offset), k in zip(e[b:b1].tolist(), which[b:b1].tolist(), strict=True):
                c = conns[k]
                try:
                    raw = self._record(self._load(chunk_pos), offset, c.id)
                except (ValueError, struct.error) as exc:
                    if on_error is None:
                        raise
                    on_error(c, t, exc)
                    continue
                yield c, t, raw

    def close(self) -> None:
        self._chunk = (-1, None)
        if self._mmap is not None:
            try:
                self._mmap.close()
            except BufferError:  # messages still reference the mapping: it is unmapped when they go
                pass
            self._mmap = None
        self._file.close()


def indexed_messages(reader) -> Ros1IndexedMessages | None:
    """The zero-copy message source for an open ``rosbags.highlevel.AnyReader`` over one ROS1
    bag, or None (ROS2 bags, recovery readers, several bags, an unexpected rosbags version)."""
    readers = getattr(reader, "readers", None)
    if not readers or len(readers) != 1:
        return None
    r = readers[0]
    if not all(hasattr(r, a) for a in ("indexes", "chunks", "path", "connections")):
        return None
    if any(c.owner is not r for c in reader.connections):
        return None
    src = Ros1IndexedMessages(r)
    try:  # the index entries must be (time, chunk_pos, offset) rows pointing at known chunks
        e = src._entries(reader.connections[0].id) if reader.connections else np.zeros((0, 3), np.int64)
        if e.ndim != 2 or e.shape[1] != 3 or (len(e) and int(e[0, 1]) not in r.chunks):
            raise ValueError(f"index entries of shape {e.shape}")
    except Exception:  # noqa: BLE001 - another rosbags index layout: read through rosbags instead
        src.close()
        return None
    return src
