"""Open any log lvio reads from its path: ``open_dataset(path, topics=None) -> Dataset``.

Dispatch: ``*.bag`` (ROS1), a ROS2 bag folder (has ``metadata.yaml``) or a ``*.db3``/``*.mcap``
file inside one, an EuRoC folder (has ``mav0/``, or is ``mav0``), ``*.pcap`` (Velodyne packets).
"""

from __future__ import annotations

from pathlib import Path

from lvio.datasets.base import Dataset

from lvio.errors import DataError

IMAGE_OPTIONS = ("image_mode", "image_reduce", "decode_threads")  # camera options of the bag / EuRoC loaders
SUPPORTED = ("ROS1 .bag", "ROS2 bag folder (metadata.yaml) or its .db3/.mcap", "EuRoC folder (mav0/)",
             "Velodyne .pcap")


def dataset_kind(path: Path) -> str:
    """'ros1', 'ros2', 'euroc' or 'pcap' for a path (DataError for anything else)."""
    if not path.exists():
        raise DataError("path does not exist", str(path), f"give one of: {', '.join(SUPPORTED)}")
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == ".bag":
            return "ros1"
        if suffix in (".pcap", ".pcapng"):
            return "pcap"
        if suffix in (".db3", ".mcap"):
            if (path.parent / "metadata.yaml").exists():
                return "ros2"
            raise DataError(f"{suffix} file without metadata.yaml next to it", str(path),
                            "give the ROS2 bag folder that holds metadata.yaml (e.g. from 'ros2 bag record')")
    elif (path / "metadata.yaml").exists():
        return "ros2"
    elif (path / "mav0").is_dir() or (path.name == "mav0" and (path / "imu0").is_dir()):
        return "euroc"
    raise DataError("unsupported log", str(path), f"lvio reads: {', '.join(SUPPORTED)}")


def open_dataset(path: str | Path, topics=None, **options) -> Dataset:
    """A :class:`~lvio.datasets.base.Dataset` for ``path``.

    ``topics``: a :class:`~lvio.datasets.rosbag.BagTopics` (or ``"lidar=/x,imu=/y"``) for bags;
    ``options`` go to the loader, e.g. ``image_mode="gray", image_reduce=2`` (bags and EuRoC:
    grayscale at half size, what the visual front end uses; see :class:`~lvio.datasets.images.ImageDecode`).
    """
    path = Path(path)
    kind = dataset_kind(path)
    if kind in ("ros1", "ros2"):
        from lvio.datasets.rosbag import BagTopics, RosbagDataset

        if isinstance(topics, str):
            topics = BagTopics.parse(topics)
        return RosbagDataset(path.parent if path.is_file() and kind == "ros2" else path, topics, **options)
    if topics and (isinstance(topics, str) or any(vars(topics).values())):
        raise DataError(f"topics apply to bags only, not to a {kind} log", str(path), "drop --topics")
    if kind == "euroc":
        from lvio.datasets.euroc import EurocDataset

        options.pop("decode_threads", None)  # frames are decoded when read, no pool
        return EurocDataset(path, **options)
    from lvio.datasets.pcap import PcapDataset  # the Velodyne pcap loader, imported only when needed

    for key in IMAGE_OPTIONS:  # a LiDAR-only log: how images would be decoded does not apply
        options.pop(key, None)
    return PcapDataset(path, **options)
