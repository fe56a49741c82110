"""Trajectories from rosbag topics (ROS1 .bag, ROS2 sqlite3/mcap), opened like the sensor loader does.

Message types read as poses ``T_parent_child`` stamped with their header time:

- ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped``, ``TransformStamped``;
- ``nav_msgs/Odometry`` (pose of ``child_frame_id`` in ``header.frame_id``);
- ``nav_msgs/Path``: the **last** message on the topic (the newest, usually optimised, full
  trajectory), one pose per element with its own stamp;
- ``tf2_msgs/TFMessage`` (``/tf``): the transforms with the requested parent and child frame
  (direct edges only, no chaining), selected as ``"/tf:parent->child"``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from lvio.datasets.trajectory import Trajectory, _finish

from lvio.errors import DataError

POSE_TYPES = {
    "geometry_msgs/msg/PoseStamped": "pose",
    "geometry_msgs/msg/PoseWithCovarianceStamped": "pose_cov",
    "geometry_msgs/msg/TransformStamped": "transform",
    "nav_msgs/msg/Odometry": "odometry",
    "nav_msgs/msg/Path": "path",
    "tf2_msgs/msg/TFMessage": "tf",
    "tf/msg/tfMessage": "tf",
}


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _pose_row(pose) -> list[float]:
    p, q = pose.position, pose.orientation
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def _tf_row(tr) -> list[float]:
    p, q = tr.translation, tr.rotation
    return [p.x, p.y, p.z, q.x, q.y, q.z, q.w]


def _open(path: Path):
    """The foundation's bag opener (:mod:`lvio.datasets.rosbag`: AnyReader, or a salvage reader for
    a ROS1 bag with a damaged index); plain AnyReader if that module is unavailable."""
    if not path.exists():
        raise DataError("bag not found", str(path), "check the path")
    try:
        from lvio.datasets.rosbag import BagStats, _open_reader
    except ImportError:
        _open_reader = None
    if _open_reader is not None:
        return _open_reader(path, BagStats())
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path])
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises several unrelated types for unreadable files
        raise DataError(f"cannot open bag: {exc}", str(path), "pass a ROS1 .bag or a ROS2 bag folder/.db3/.mcap") from exc
    return reader


def trajectory_topics(path: str | Path) -> list[tuple[str, str, int]]:
    """(topic, message type, count) of every topic in the bag that carries poses."""
    reader = _open(Path(path))
    try:
        return [(c.topic, c.msgtype, c.msgcount) for c in reader.connections if c.msgtype in POSE_TYPES]
    finally:
        reader.close()


def read_bag_trajectory(path: str | Path, topic: str | None = None, *, duplicates: str = "error") -> Trajectory:
    """Trajectory on ``topic`` of the bag at ``path`` (see the module docstring).

    ``topic`` may be omitted when exactly one pose topic exists; for TF give
    ``"/tf:parent->child"`` (e.g. ``"/tf:odom->base_link"``). The trajectory's ``frame`` is the
    child frame id.
    """
    path = Path(path)
    tf_pair: tuple[str, str] | None = None
    if topic and ":" in topic:
        topic, pair = topic.split(":", 1)
        if "->" not in pair:
            raise DataError(f"TF selection {pair!r} is not 'parent->child'", str(path), "e.g. /tf:odom->base_link")
        a, b = (s.strip().lstrip("/") for s in pair.split("->", 1))
        tf_pair = (a, b)
    reader = _open(path)
    try:
        conns = [c for c in reader.connections if c.msgtype in POSE_TYPES]
        if topic is None:
            topics = sorted({c.topic for c in conns})
            if len(topics) != 1:
                raise DataError(f"{len(topics)} pose topics in the bag: {topics}", str(path),
                                "choose one with --topic (TF as /tf:parent->child)")
            topic = topics[0]
        sel = [c for c in conns if c.topic == topic]
        if not sel:
            have = sorted({f"{c.topic} ({c.msgtype})" for c in reader.connections})
            raise DataError(f"topic {topic!r} not found or carries no poses; topics: {have}", str(path),
                            "choose a PoseStamped/Odometry/Path/TF topic")
        kind = POSE_TYPES[sel[0].msgtype]
        if kind == "tf" and tf_pair is None:
            raise DataError("a TF topic needs the frames to follow", str(path), f"pass {topic}:parent->child")
        t: list[float] = []
        rows: list[list[float]] = []
        child = ""
        last_path = None
        for conn, _, raw in reader.messages(connections=sel):
            msg = reader.deserialize(raw, conn.msgtype)
            if kind == "pose":
                t.append(_stamp(msg.header))
                rows.append(_pose_row(msg.pose))
            elif kind == "pose_cov":
                t.append(_stamp(msg.header))
                rows.append(_pose_row(msg.pose.pose))
            elif kind == "odometry":
                t.append(_stamp(msg.header))
                rows.append(_pose_row(msg.pose.pose))
                child = msg.child_frame_id
            elif kind == "transform":
                t.append(_stamp(msg.header))
                rows.append(_tf_row(msg.transform))
                child = msg.child_frame_id
            elif kind == "path":
                last_path = msg
            else:
                for tr in msg.transforms:
                    if (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/")) == tf_pair:
                        t.append(_stamp(tr.header))
                        rows.append(_tf_row(tr.transform))
        if kind == "path" and last_path is not None:
            t = [_stamp(ps.header) for ps in last_path.poses]
            rows = [_pose_row(ps.pose) for ps in last_path.poses]
        if kind == "tf" and tf_pair is not None:
            child = tf_pair[1]
    finally:
        reader.close()
    where = f"{path}:{topic}"
    if not rows:
        what = f"no transform {tf_pair[0]}->{tf_pair[1]}" if tf_pair else "no poses"
        raise DataError(f"{what} on {topic}", str(path), "check the topic / frame names (lvio info lists topics)")
    arr = np.asarray(rows, float)
    index = np.arange(1, len(arr) + 1)  # message numbers stand in for line numbers in errors
    name = f"{path.stem}{topic.replace('/', '_')}"
    return _finish(np.asarray(t, float), arr[:, :3], arr[:, 3:7], index, where, name, child, duplicates,
                   "path element" if kind == "path" else "message")
