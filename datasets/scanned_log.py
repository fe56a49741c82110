"""The part of rosbags' AnyReader interface that the recovery readers share.

A recovery reader scans a damaged log from its start, keeps an in-memory index of every complete
message it finds and serves them the way :class:`lvio.datasets.rosbag.RosbagDataset` reads an
AnyReader: ``connections``, ``start_time`` / ``end_time``, ``messages(connections, start, stop)``,
``deserialize``, plus ``bag_times`` (receive times from the index, no decoding).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class ScannedLog:
    """What a salvage reader shares: an in-memory index ``(time ns, conn id, chunk no, offset)`` of
    every complete message found by a sequential scan, and the subset of AnyReader's interface
    that :class:`~lvio.datasets.rosbag.RosbagDataset` uses. Subclasses load chunks and cut payloads out of them."""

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


def bag_info(folder: Path) -> dict:
    """``rosbag2_bagfile_information`` of a ROS2 bag's metadata.yaml ({} when unreadable)."""
    import yaml

    try:
        meta = yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except Exception:  # noqa: BLE001 - no usable metadata
        return {}
    return meta if isinstance(meta, dict) else {}


def message_compression(folder: Path) -> str:
    """'zstd' when a ROS2 bag's metadata.yaml says messages are compressed one by one, else ''."""
    meta = bag_info(folder)
    if str(meta.get("compression_mode", "")).lower() == "message":
        return str(meta.get("compression_format", "") or "")
    return ""
