"""ROS message type names lvio reads, and registering message definitions in a rosbags typestore.

Shared by the bag reader (:mod:`lvio.datasets.rosbag`), the recovery readers and the bag writer.
"""

from __future__ import annotations

from lvio.records import SensorKind

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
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



def register_msgdef(store, msgtype: str, msgdef) -> None:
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

