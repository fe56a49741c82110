"""Write lvio measurements into ROS1 ``.bag`` or ROS2 (mcap / sqlite3) bags, streaming.

:func:`write_bag` is the one-call API (the simulator and the tests use it); :class:`BagWriter`
is the lower level: arbitrary PointCloud2 layouts (:meth:`BagWriter.write_cloud`, any structured
array, any time-field convention), VelodyneScan packet messages, raw or compressed images.

Layouts written:

- LidarScan -> sensor_msgs/PointCloud2 in the velodyne_pointcloud ``PointcloudXYZIRT`` layout,
  packed, ``point_step`` 22: x 0, y 4, z 8, intensity 12 (float32), ring 16 (uint16), time 18
  (float32 s since the header stamp); header stamp = sweep start, bag (receive) time = last
  point's time, as a driver publishes it. ``padded=True`` writes PCL's 32-byte layout instead.
- ImuBatch -> one sensor_msgs/Imu per sample (orientation unknown: covariance[0] = -1, REP 145).
- Image -> sensor_msgs/CompressedImage (``jpeg``/``png``; 16-bit images always PNG) or
  sensor_msgs/Image (``raw``: the record's encoding as-is, e.g. mono8, bgr8, mono16, bayer_rggb8).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from lvio.datasets.images import RAW_ENCODINGS, encode_compressed, raw_layout
from lvio.datasets.pointcloud2 import pointfields, structured_cloud
from lvio.datasets.rosbag import COMPRESSED, IMAGE, IMU, POINTCLOUD2, VELODYNE_SCAN, register_velodyne

from lvio.errors import DataError
from lvio.records import Image, ImuBatch, LidarScan, Measurement

BagFormat = Literal["bag", "mcap", "db3"]
ImageFormat = Literal["jpeg", "png", "raw"]

DEFAULT_FRAMES = {"lidar": "velodyne", "imu": "imu_link", "camera": "camera"}


def default_topics(image_format: ImageFormat = "jpeg") -> dict[str, str]:
    """kind -> topic used by :func:`write_bag` when none is given."""
    return {"lidar": "/velodyne_points", "imu": "/imu/data",
            "camera": "/camera/image_raw" if image_format == "raw" else "/camera/image_raw/compressed"}


def _ns(t: float) -> int:
    return int(round(float(t) * 1e9))


class BagWriter:
    """Streaming writer; use as a context manager. ``path``: the .bag file, or the ROS2 bag folder.

    ``compression``: ``none``; ``lz4`` or ``bz2`` chunks (ROS1); ``zstd`` per message (ROS2).
    """

    def __init__(self, path: str | Path, fmt: BagFormat = "bag", compression: str = "none"):
        from rosbags.typesys import Stores, get_typestore

        if fmt not in ("bag", "mcap", "db3"):
            raise DataError(f"unknown bag format {fmt!r}", "write_bag", "use 'bag', 'mcap' or 'db3'")
        path = Path(path)
        if fmt == "bag" and path.suffix != ".bag":
            path = path.with_suffix(".bag")
        if fmt != "bag" and path.suffix in (".mcap", ".db3"):
            path = path.with_suffix("")
        if path.exists():
            raise DataError("output exists already", str(path), "remove it or choose another name")
        self.path, self.fmt = path, fmt
        self.ros1 = fmt == "bag"
        self.typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        register_velodyne(self.typestore)
        self._T = self.typestore.types
        self._conns: dict[tuple[str, str], object] = {}
        self._seq = 0
        if self.ros1:
            from rosbags.rosbag1 import Writer

            self._writer = Writer(path)
            if compression in ("lz4", "bz2"):
                self._writer.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
            elif compression != "none":
                raise DataError(f"ROS1 bags compress chunks with lz4 or bz2, not {compression!r}", str(path))
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
            self._writer = Writer(path, version=9, storage_plugin=plugin)
            if compression == "zstd":
                from rosbags.rosbag2 import CompressionFormat, CompressionMode

                self._writer.set_compression(CompressionMode.MESSAGE, CompressionFormat.ZSTD)
            elif compression != "none":
                raise DataError(f"ROS2 bags compress messages with zstd, not {compression!r}", str(path))
        self._writer.open()
        self.counts: dict[str, int] = {}

    # --- plumbing ------------------------------------------------------------------------------
    def _time(self, t: float):
        sec, nsec = divmod(_ns(t), 10**9)
        return self._T["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int(nsec))

    def header(self, stamp: float, frame_id: str):
        H = self._T["std_msgs/msg/Header"]
        if self.ros1:
            self._seq += 1
            return H(seq=self._seq, stamp=self._time(stamp), frame_id=frame_id)
        return H(stamp=self._time(stamp), frame_id=frame_id)

    def write_msg(self, topic: str, msgtype: str, msg, bag_time: float) -> None:
        """Serialize and write one message object at receive time ``bag_time`` (s)."""
        data = (self.typestore.serialize_ros1(msg, msgtype) if self.ros1
                else self.typestore.serialize_cdr(msg, msgtype))
        self.write_raw(topic, msgtype, data, bag_time)

    def write_raw(self, topic: str, msgtype: str, data: bytes | memoryview, bag_time: float) -> None:
        """Write already serialized bytes (ROS1 or CDR, matching the bag) on a topic."""
        key = (topic, msgtype)
        conn = self._conns.get(key)
        if conn is None:
            conn = self._conns[key] = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
        self._writer.write(conn, _ns(bag_time), data)
        self.counts[topic] = self.counts.get(topic, 0) + 1

    # --- messages ------------------------------------------------------------------------------
    def write_cloud(self, topic: str, stamp: float, points: np.ndarray, frame_id: str = "velodyne",
                    bag_time: float | None = None, height: int = 1, is_dense: bool = False) -> None:
        """Any structured array as a PointCloud2 (fields, offsets and point_step from its dtype).

        ``height`` > 1 writes an organised cloud (``len(points)`` must divide by it). Big-endian
        dtypes set ``is_bigendian``.
        """
        if points.dtype.names is None:
            raise DataError("write_cloud needs a structured array (named fields)", topic)
        PF = self._T["sensor_msgs/msg/PointField"]
        fields = [PF(name=n, offset=o, datatype=d, count=c) for n, o, d, c in pointfields(points.dtype)]
        orders = {points.dtype.fields[n][0].byteorder for n in points.dtype.names} - {"=", "|"}
        big = orders == {">"}
        n = len(points)
        if n % height:
            raise DataError(f"{n} points do not fill {height} rows", topic)
        width = n // height
        msg = self._T[POINTCLOUD2](
            header=self.header(stamp, frame_id), height=height, width=width, fields=fields, is_bigendian=big,
            point_step=points.dtype.itemsize, row_step=points.dtype.itemsize * width,
            data=np.ascontiguousarray(points).view(np.uint8).reshape(-1), is_dense=is_dense)
        self.write_msg(topic, POINTCLOUD2, msg, stamp if bag_time is None else bag_time)

    def write_scan(self, scan: LidarScan, topic: str = "/velodyne_points", frame_id: str | None = None,
                   padded: bool = False) -> None:
        """A LidarScan in the Velodyne driver layout; bag time = the last point's time."""
        end = scan.stamp + (float(scan.t_offset.max()) if scan.t_offset is not None and len(scan) else 0.0)
        self.write_cloud(topic, scan.stamp, structured_cloud(scan, padded), frame_id or scan.frame_id or "velodyne",
                         bag_time=end)

    def write_imu(self, batch: ImuBatch, topic: str = "/imu/data", frame_id: str = "imu_link") -> None:
        """One sensor_msgs/Imu per sample."""
        Imu, V3, Q = self._T[IMU], self._T["geometry_msgs/msg/Vector3"], self._T["geometry_msgs/msg/Quaternion"]
        unknown = np.zeros(9)
        unknown[0] = -1.0
        zeros = np.zeros(9)
        for t, w, a in zip(batch.t.tolist(), batch.gyro.tolist(), batch.accel.tolist(), strict=True):
            msg = Imu(header=self.header(t, frame_id), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
                      orientation_covariance=unknown, angular_velocity=V3(x=w[0], y=w[1], z=w[2]),
                      angular_velocity_covariance=zeros, linear_acceleration=V3(x=a[0], y=a[1], z=a[2]),
                      linear_acceleration_covariance=zeros)
            self.write_msg(topic, IMU, msg, t)

    def write_image(self, img: Image, topic: str, frame_id: str = "camera", image_format: ImageFormat = "jpeg",
                    jpeg_quality: int = 90) -> None:
        """CompressedImage (jpeg/png) or Image (raw, the record's encoding as-is)."""
        if image_format == "raw":
            enc, h, w, step, data = raw_layout(img)
            msg = self._T[IMAGE](header=self.header(img.stamp, frame_id), height=h, width=w, encoding=enc,
                                 is_bigendian=0, step=step, data=data)
            self.write_msg(topic, IMAGE, msg, img.stamp)
            return
        arr = img.array
        if img.encoding in ("rgb8", "rgba8", "bgra8") or img.encoding.startswith("bayer"):
            arr = cv2.cvtColor(arr, RAW_ENCODINGS[img.encoding][2])  # compressed images hold bgr8 / mono
        fmt, data = encode_compressed(arr, "png" if image_format == "png" else "jpeg", jpeg_quality)
        msg = self._T[COMPRESSED](header=self.header(img.stamp, frame_id), format=fmt, data=data)
        self.write_msg(topic, COMPRESSED, msg, img.stamp)

    def write_velodyne_scan(self, topic: str, packets: list[tuple[float, bytes]], frame_id: str = "velodyne",
                            stamp: float | None = None) -> None:
        """velodyne_msgs/VelodyneScan from (packet stamp s, 1206 bytes) pairs; bag time = last packet."""
        if not packets:
            raise DataError("a VelodyneScan needs at least one packet", topic)
        P = self._T["velodyne_msgs/msg/VelodynePacket"]
        pk = []
        for t, data in packets:
            buf = np.frombuffer(bytes(data), dtype=np.uint8)
            if buf.size != 1206:
                raise DataError(f"Velodyne data packets have 1206 bytes, got {buf.size}", topic)
            pk.append(P(stamp=self._time(t), data=buf))
        head_t = packets[-1][0] if stamp is None else stamp
        msg = self._T[VELODYNE_SCAN](header=self.header(head_t, frame_id), packets=pk)
        self.write_msg(topic, VELODYNE_SCAN, msg, packets[-1][0])

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_bag(path: str | Path, measurements: Iterable[Measurement], fmt: BagFormat = "bag",
              topics: dict[str, str] | None = None, image_format: ImageFormat = "jpeg", jpeg_quality: int = 90,
              frame_ids: dict | None = None) -> Path:
    """Write measurements as they are yielded (nothing is held) and return the bag's path.

    ``topics``/``frame_ids``: kind (lidar, imu, camera) -> topic / frame id, merged over the
    defaults (:func:`default_topics`, ``velodyne``/``imu_link``/``camera``).
    """
    names = {**default_topics(image_format), **(topics or {})}
    frames = {**DEFAULT_FRAMES, **(frame_ids or {})}
    with BagWriter(path, fmt) as w:
        for m in measurements:
            if isinstance(m, ImuBatch):
                w.write_imu(m, names["imu"], frames["imu"])
            elif isinstance(m, LidarScan):
                w.write_scan(m, names["lidar"], frames["lidar"])
            elif isinstance(m, Image):
                w.write_image(m, names["camera"], frames["camera"], image_format, jpeg_quality)
            else:
                raise DataError(f"cannot write a {type(m).__name__} into a bag", str(path),
                                "give ImuBatch, LidarScan or Image records")
    return w.path
