"""EuRoC MAV / ASL folder layout as a :class:`~lvio.datasets.base.Dataset`.

Reads ``mav0/cam0`` (data.csv + PNGs, loaded lazily by index or time), ``mav0/imu0``
(data.csv: t[ns], w xyz [rad/s], a xyz [m/s^2]), ``mav0/state_groundtruth_estimate0`` (via
:func:`lvio.datasets.trajectory.read_asl_csv`) and the ``sensor.yaml`` files: ``T_BS`` is the
sensor's pose in the body (= IMU) frame, i.e. ``T_imu_cam`` in lvio's notation (Burri et al.,
"The EuRoC micro aerial vehicle datasets", IJRR 2016, Sec. 3); pinhole intrinsics
``[fu, fv, cu, cv]`` with radial-tangential distortion; IMU noise densities and random walks.
There is no LiDAR. Camera and IMU share one clock (time offsets 0).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from functools import cached_property
from pathlib import Path

import numpy as np
import yaml
from lvio.datasets.base import TopicInfo
from lvio.datasets.images import ImageDecode, ImageMode, decode_buffer
from lvio.datasets.trajectory import Trajectory, read_asl_csv

from lvio.calibration import Calibration, CameraModel, ImuNoise, invert_T, validate_transform
from lvio.errors import DataError
from lvio.records import Image, ImuBatch, Measurement, SensorKind

DISTORTION_NAMES = {"radial-tangential": "radtan", "radtan": "radtan", "equidistant": "equidistant"}


def read_sensor_yaml(path: Path) -> dict:
    """An ASL sensor.yaml (OpenCV's ``%YAML:1.0`` first line is dropped)."""
    if not path.exists():
        raise DataError("sensor.yaml not found", str(path), "an EuRoC sensor folder holds data.csv and sensor.yaml")
    text = path.read_text()
    if text.startswith("%YAML"):
        text = text.split("\n", 1)[1] if "\n" in text else ""
    try:
        return yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise DataError(f"sensor.yaml is not valid YAML ({exc.__class__.__name__})", str(path)) from None


def T_BS(cfg: dict, where: str) -> np.ndarray:
    """The 4x4 ``T_BS`` of a sensor.yaml (rows x cols, row-major data), validated."""
    t = cfg.get("T_BS")
    if not isinstance(t, dict) or "data" not in t:
        raise DataError("sensor.yaml has no T_BS {rows, cols, data}", where)
    arr = np.asarray(t["data"], dtype=float).reshape(int(t.get("rows", 4)), int(t.get("cols", 4)))
    return validate_transform(arr, f"{where}: T_BS")


def _read_csv(path: Path, ncols: int) -> np.ndarray:
    if not path.exists():
        raise DataError("data.csv not found", str(path), "check the EuRoC folder layout (mav0/<sensor>/data.csv)")
    try:
        arr = np.loadtxt(path, delimiter=",", comments="#", dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DataError(f"data.csv is malformed ({exc})", str(path)) from None
    if arr.size and arr.shape[1] < ncols:
        raise DataError(f"data.csv has {arr.shape[1]} columns, expected {ncols}", str(path))
    return arr


class EurocDataset:
    """An EuRoC ASL folder (the one holding ``mav0/``, or ``mav0`` itself).

    ``imu_batch_max``: IMU samples per ImuBatch at most; between two camera frames the IMU comes
    as one batch (or several when the gap holds more samples). ``image_mode`` / ``image_reduce``:
    how frames are decoded (:class:`lvio.datasets.images.ImageDecode`; the calibration stays that
    of the full-size camera: ``calibration.camera.scaled(image.reduction)``).
    """

    def __init__(self, path: str | Path, camera: str = "cam0", imu_batch_max: int = 200,
                 image_mode: ImageMode = "unchanged", image_reduce: int = 1):
        root = Path(path)
        self.mav0 = root if root.name == "mav0" else root / "mav0"
        if not self.mav0.is_dir():
            raise DataError("not an EuRoC folder (no mav0/ inside)", str(root),
                            "give the folder that contains mav0/ (e.g. V1_01_easy/)")
        self.path = root
        self.name = (root.parent.name if root.name == "mav0" else root.name) or "euroc"
        self.camera_name = camera
        self.imu_batch_max = int(imu_batch_max)
        self.image_decode = ImageDecode(image_mode, int(image_reduce))
        imu = _read_csv(self.mav0 / "imu0" / "data.csv", 7)
        self._imu_ns = imu[:, 0].astype(np.int64) if imu.size else np.zeros(0, np.int64)
        # float64 seconds lose ~0.1 us at epoch scale: keep ns for the index, seconds for records.
        self.imu_t = self._imu_ns * 1e-9
        self.imu_gyro = imu[:, 1:4] if imu.size else np.zeros((0, 3))
        self.imu_accel = imu[:, 4:7] if imu.size else np.zeros((0, 3))
        cam_dir = self.mav0 / camera
        self._cam_dir = cam_dir
        self._frames: list[str] = []
        self.cam_t = np.zeros(0)
        if (cam_dir / "data.csv").exists():
            ns, names = [], []
            for line in (cam_dir / "data.csv").read_text().splitlines():
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                a, _, b = s.partition(",")
                ns.append(int(a))
                names.append(b.strip())
            self.cam_t = np.asarray(ns, dtype=np.int64) * 1e-9
            self._frames = names

    # --- Dataset protocol --------------------------------------------------------------------
    @property
    def sensors(self) -> set[SensorKind]:
        out: set[SensorKind] = set()
        if len(self.imu_t):
            out.add("imu")
        if len(self.cam_t):
            out.add("camera")
        return out

    @property
    def time_range(self) -> tuple[float, float]:
        ts = [t for t in (self.imu_t, self.cam_t) if len(t)]
        if not ts:
            return (float("nan"), float("nan"))
        return (min(float(t[0]) for t in ts), max(float(t[-1]) for t in ts))

    @cached_property
    def calibration(self) -> Calibration:
        cam = read_sensor_yaml(self._cam_dir / "sensor.yaml")
        imu = read_sensor_yaml(self.mav0 / "imu0" / "sensor.yaml")
        where = str(self._cam_dir / "sensor.yaml")
        T_body_imu = T_BS(imu, str(self.mav0 / "imu0" / "sensor.yaml"))
        T_imu_cam = invert_T(T_body_imu) @ T_BS(cam, where)
        fu, fv, cu, cv = (float(x) for x in cam["intrinsics"])
        w, h = (int(x) for x in cam["resolution"])
        dist = DISTORTION_NAMES.get(str(cam.get("distortion_model", "none")), "none")
        camera = CameraModel(width=w, height=h, fx=fu, fy=fv, cx=cu, cy=cv, distortion_model=dist,
                             distortion=[float(x) for x in cam.get("distortion_coefficients", [])] if dist != "none" else [])
        noise = ImuNoise(gyro_noise_density=float(imu["gyroscope_noise_density"]),
                         gyro_random_walk=float(imu["gyroscope_random_walk"]),
                         accel_noise_density=float(imu["accelerometer_noise_density"]),
                         accel_random_walk=float(imu["accelerometer_random_walk"]),
                         rate_hz=float(imu.get("rate_hz", 200.0)))
        return Calibration(T_imu_cam=T_imu_cam, camera=camera, imu=noise).validate()

    @cached_property
    def ground_truth(self) -> Trajectory | None:
        """state_groundtruth_estimate0 as T_world_body (None when the folder has none)."""
        p = self.mav0 / "state_groundtruth_estimate0" / "data.csv"
        return read_asl_csv(p) if p.exists() else None

    def topics(self) -> dict[str, TopicInfo]:
        out: dict[str, TopicInfo] = {}
        if len(self.imu_t):
            out["imu0"] = TopicInfo("imu0", "imu", "euroc/imu0 csv", len(self.imu_t), float(self.imu_t[0]),
                                    float(self.imu_t[-1]))
        if len(self.cam_t):
            first = self.image(0)
            out[self.camera_name] = TopicInfo(self.camera_name, "camera", "euroc/png", len(self.cam_t),
                                              float(self.cam_t[0]), float(self.cam_t[-1]),
                                              {"width": first.size[0], "height": first.size[1],
                                               "encoding": first.encoding})
        return out

    def stamps(self, topic: str) -> np.ndarray:
        """Measurement times of one stream (no decoding)."""
        return {"imu0": self.imu_t, self.camera_name: self.cam_t}[topic]

    # --- random access -----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.cam_t)

    def image(self, i: int) -> Image:
        """Frame ``i`` (read from disk now)."""
        if not 0 <= i < len(self._frames):
            raise IndexError(f"frame {i} out of range 0..{len(self._frames) - 1}")
        p = self._cam_dir / "data" / self._frames[i]
        arr = decode_buffer(np.fromfile(p, np.uint8), self.image_decode) if p.is_file() else None
        if arr is None:
            raise DataError("image missing or unreadable", str(p), "check the cam0/data folder")
        enc = "bgr8" if arr.ndim == 3 else ("mono16" if arr.dtype == np.uint16 else "mono8")
        return Image(stamp=float(self.cam_t[i]), array=arr, encoding=enc, topic=self.camera_name,
                     frame_id=self.camera_name, reduction=self.image_decode.reduce)

    def index_at(self, t: float) -> int:
        """Index of the first frame with stamp >= t."""
        return int(np.searchsorted(self.cam_t, t, side="left"))

    def image_at(self, t: float) -> Image:
        """The frame nearest to time t."""
        i = int(np.clip(self.index_at(t), 0, len(self.cam_t) - 1))
        if i > 0 and abs(self.cam_t[i - 1] - t) < abs(self.cam_t[i] - t):
            i -= 1
        return self.image(i)

    def imu(self, start: float | None = None, end: float | None = None) -> ImuBatch:
        """All IMU samples with start <= t < end as one batch."""
        i0 = 0 if start is None else int(np.searchsorted(self.imu_t, start, side="left"))
        i1 = len(self.imu_t) if end is None else int(np.searchsorted(self.imu_t, end, side="left"))
        return ImuBatch(self.imu_t[i0:i1], self.imu_gyro[i0:i1], self.imu_accel[i0:i1], "imu0")

    def __iter__(self) -> Iterator[Measurement]:
        return self.read()

    def read(self, start: float | None = None, end: float | None = None,
             kinds: Iterable[SensorKind] | None = None) -> Iterator[Measurement]:
        """IMU batches and frames in time order; seeking is a binary search (no skipping)."""
        want = set(kinds) if kinds is not None else self.sensors
        lo = -np.inf if start is None else start
        hi = np.inf if end is None else end
        c0, c1 = np.searchsorted(self.cam_t, [lo, hi], side="left") if "camera" in want else (0, 0)
        i0, i1 = np.searchsorted(self.imu_t, [lo, hi], side="left") if "imu" in want else (0, 0)
        i = int(i0)
        for c in range(int(c0), int(c1)):
            t_img = self.cam_t[c]
            j = int(np.searchsorted(self.imu_t, t_img, side="right"))  # samples at t <= t_img go first
            yield from self._imu_batches(i, min(j, int(i1)))
            i = max(i, min(j, int(i1)))
            yield self.image(c)
        yield from self._imu_batches(i, int(i1))

    def _imu_batches(self, i: int, j: int) -> Iterator[ImuBatch]:
        for k in range(i, j, self.imu_batch_max):
            e = min(k + self.imu_batch_max, j)
            yield ImuBatch(self.imu_t[k:e], self.imu_gyro[k:e], self.imu_accel[k:e], "imu0")
