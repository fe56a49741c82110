"""sensor_msgs/PointCloud2 -> :class:`~lvio.records.LidarScan`, across driver conventions.

The message's ``fields`` (name, offset, datatype, count), ``point_step``, ``row_step`` and
``is_bigendian`` define a numpy structured dtype; the payload is viewed through it without a
copy (:func:`cloud_array`). Then :func:`decode_pointcloud2`

1. drops points with NaN/inf coordinates or exactly (0, 0, 0) (drivers' "no return") and counts them;
2. finds the per-point time field (``time`` float s, Velodyne; ``t`` uint32 ns, Ouster;
   ``timestamp`` float64 absolute s, Hesai; ``offset_time`` uint32 ns, Livox; ...), infers its
   unit by requiring the span of offsets to fit one sweep (``sweep_span_s``, 0.02..0.25 s) and
   turns absolute stamps into offsets from the header stamp (:func:`infer_time_offsets`);
3. takes ``ring`` when present or reconstructs it from the elevation angle by clustering the
   elevation histogram into beams (:func:`rings_from_elevation`; VLP-16: 16 beams at -15..+15 deg).

What it found goes into ``LidarScan.meta``: n_raw, n_invalid, time_field, time_unit,
ring_source (``field`` / ``elevation`` / ``none``) and notes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lvio.errors import DataError
from lvio.records import LidarScan

# sensor_msgs/PointField datatype codes -> numpy base types.
POINTFIELD_DTYPES: dict[int, str] = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
POINTFIELD_CODES: dict[str, int] = {v: k for k, v in POINTFIELD_DTYPES.items()}

# Per-point time fields by driver convention, most common first, with the unit each driver uses
# (None: decide from the datatype; float -> s, integer -> ns). The unit is always validated.
TIME_FIELDS: dict[str, str | None] = {
    "time": "s",  # velodyne_pointcloud, LIO-SAM (float32 s relative to the header stamp)
    "t": "ns",  # Ouster (uint32 ns relative)
    "timestamp": None,  # Hesai / Robosense (float64 absolute s), some drivers uint64 ns
    "offset_time": "ns",  # Livox (uint32 ns relative)
    "time_stamp": None,
    "time_offset": None,
    "timeoffset": None,
    "rel_time": None,
    "ts": None,
    "stamp": None,
}
RING_FIELDS = ("ring", "line", "channel", "laser_id", "laser")
UNIT_SCALES: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}


@dataclass(frozen=True)
class CloudOptions:
    """How clouds are interpreted. ``sweep_span_s``: (min, max) span of per-point times after
    unit conversion that counts as one sweep; ``n_rings``: beams to reconstruct when the cloud
    has no ring field (16 for a VLP-16; 0 disables reconstruction)."""

    sweep_span_s: tuple[float, float] = (0.02, 0.25)
    n_rings: int = 16
    ring_tolerance_deg: float = 0.4


@dataclass(frozen=True)
class TimeInfo:
    """Result of :func:`infer_time_offsets`."""

    t_offset: np.ndarray | None  # float32 s >= 0 since ``stamp``
    stamp: float  # sweep start (s)
    unit: str  # s / ms / us / ns / none
    absolute: bool
    note: str = ""


_DTYPES: dict[tuple, np.dtype] = {}  # (fields, point_step, big-endian) -> dtype: one per cloud layout


def cloud_dtype(fields, point_step: int, is_bigendian: bool = False) -> np.dtype:
    """Structured dtype for one point: every PointField at its offset, itemsize ``point_step``."""
    key = (tuple((str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in fields), int(point_step),
           bool(is_bigendian))
    dt = _DTYPES.get(key)
    if dt is None:
        dt = _build_dtype(fields, point_step, is_bigendian)
        if len(_DTYPES) < 64:
            _DTYPES[key] = dt
    return dt


def _build_dtype(fields, point_step: int, is_bigendian: bool) -> np.dtype:
    names, formats, offsets = [], [], []
    order = ">" if is_bigendian else "<"
    for f in fields:
        base = POINTFIELD_DTYPES.get(int(f.datatype))
        if base is None:
            raise DataError(f"PointField {f.name!r} has unknown datatype {f.datatype}", "PointCloud2.fields",
                            "datatypes 1..8 (INT8..FLOAT64) are defined by sensor_msgs/PointField")
        if f.name in names or not f.name:  # some drivers emit padding fields with empty/duplicate names
            continue
        count = max(int(f.count), 1)
        names.append(f.name)
        formats.append(np.dtype(order + base) if count == 1 else np.dtype((order + base, (count,))))
        offsets.append(int(f.offset))
        if int(f.offset) + formats[-1].itemsize > point_step:
            raise DataError(f"field {f.name!r} (offset {f.offset}) runs past point_step {point_step}",
                            "PointCloud2.fields")
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(point_step)})


def cloud_array(msg) -> np.ndarray:
    """Zero-copy (N,) structured view of a PointCloud2's points (rows flattened)."""
    dt = cloud_dtype(msg.fields, int(msg.point_step), bool(msg.is_bigendian))
    h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h * w == 0:
        return np.zeros(0, dtype=dt)
    row = row or w * step
    need = (h - 1) * row + w * step
    if data.size < need:
        raise DataError(f"PointCloud2 payload has {data.size} bytes, {h}x{w} points of {step} bytes need {need}",
                        "PointCloud2.data", "the message is truncated or its row_step/point_step is wrong")
    if row == w * step:
        return np.frombuffer(data, dtype=dt, count=h * w)
    arr = np.ndarray(shape=(h, w), dtype=dt, buffer=data, strides=(row, step))
    return arr.reshape(-1)


def find_time_field(names) -> str | None:
    """The per-point time field of a cloud, by driver convention (None when absent)."""
    names = list(names)
    for cand in TIME_FIELDS:
        if cand in names:
            return cand
    lowered = {n.lower(): n for n in names}
    for cand in TIME_FIELDS:
        if cand in lowered:
            return lowered[cand]
    return None


def infer_time_offsets(values: np.ndarray, field: str, header_stamp: float,
                       span_range: tuple[float, float] = (0.02, 0.25)) -> TimeInfo:
    """Per-point offsets (s, >= 0) from a raw time field; the unit is the one whose span fits a sweep.

    Tries the driver's documented unit first, then s/ms/us/ns. Values within a minute of the
    header stamp (after scaling) are absolute stamps and are referenced to the header. If all
    offsets are <= 0 the header stamps the sweep END (velodyne_pointcloud >= 1.6 in some modes):
    the stamp moves to the first point and offsets become >= 0. The result is a new array, never a
    view of ``values``.
    """
    if values.size == 0:
        return TimeInfo(None, header_stamp, "none", False, "no points")
    v = np.ascontiguousarray(values)
    default = TIME_FIELDS.get(field) or ("s" if values.dtype.kind == "f" else "ns")
    order = [default] + [u for u in UNIT_SCALES if u != default]
    lo, hi = span_range
    vmin, vmax = float(v.min()), float(v.max())  # exact: float64 rounding is monotonic
    fallback: TimeInfo | None = None
    for unit in order:
        s = UNIT_SCALES[unit]
        absolute = False
        offset0 = 0.0
        mid = 0.5 * (vmin + vmax) * s
        if header_stamp > 1e3 and abs(mid - header_stamp) < 60.0:
            absolute, offset0 = True, header_stamp
        elif abs(mid) > 1e5:  # absolute in another clock than the header: reference to the first point
            absolute, offset0 = True, vmin * s
        span = (vmax - vmin) * s
        if values.dtype == np.float32 and absolute and abs(mid) > 1e5:
            fallback = fallback or TimeInfo(None, header_stamp, "none", True,
                                            f"{field} is float32 absolute time: too coarse for per-point times")
            continue
        if lo <= span <= hi:
            return _referenced(v, vmin, s, offset0, header_stamp, unit, absolute)
        if unit == default and 0 < span < lo and not absolute:
            fallback = _referenced(v, vmin, s, 0.0, header_stamp, unit, False,
                                   f"span {span:.4f} s is shorter than a sweep")
    if fallback is not None:
        return fallback
    return TimeInfo(None, header_stamp, "none", False,
                    f"{field} span {vmax - vmin:g} (raw) fits no unit for a {lo}..{hi} s sweep")


def _referenced(v: np.ndarray, vmin: float, scale: float, offset0: float, header_stamp: float, unit: str,
                absolute: bool, note: str = "") -> TimeInfo:
    """float32 offsets ``v * scale - offset0`` (float64 arithmetic), shifted to start at 0 when the
    header stamps the sweep end. ``vmin``: ``v.min()`` (min(v s - o) = vmin s - o: monotonic)."""
    r0 = vmin * scale - offset0
    stamp = header_stamp
    if r0 < 0.0:
        stamp = header_stamp + r0
        note = (note + "; " if note else "") + f"header stamps the sweep end: stamp moved by {r0:.4f} s"
    if v.dtype == np.float32 and scale == 1.0 and offset0 == 0.0 and r0 >= 0.0:
        return TimeInfo(v.copy(), stamp, unit, absolute, note)  # float32 s: the round trip is the identity
    rel = v.astype(np.float64) * scale - offset0
    if r0 < 0.0:
        rel -= r0
    return TimeInfo(rel.astype(np.float32), stamp, unit, absolute, note)


def rings_from_elevation(xyz: np.ndarray, n_rings: int = 16, tolerance_deg: float = 0.4,
                         bin_deg: float = 0.05) -> tuple[np.ndarray | None, np.ndarray]:
    """Reconstruct beam indices (0 = lowest) by clustering elevation angles.

    Histogram the elevation atan2(z, hypot(x, y)) at ``bin_deg``, smooth, pick the ``n_rings``
    most populated peaks and assign each point to the nearest peak. Valid only if at least 90 %
    of the points lie within ``tolerance_deg`` of their beam's centre (a non-spinning or
    non-repetitive scanner fails that test and gets None). Returns (ring int16 | None, centres deg).
    """
    if len(xyz) < 10 * max(n_rings, 1) or n_rings <= 0:
        return None, np.zeros(0)
    elev = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    e0, e1 = float(elev.min()) - 1.0, float(elev.max()) + 1.0
    hist, edges = np.histogram(elev, bins=max(int((e1 - e0) / bin_deg), 1), range=(e0, e1))
    k = np.arange(-5, 6)
    kernel = np.exp(-0.5 * (k / 1.5) ** 2)
    smooth = np.convolve(hist.astype(float), kernel / kernel.sum(), mode="same")
    # peaks: bins that are the maximum within +-tolerance (non-maximum suppression) and populated
    half = max(int(tolerance_deg / bin_deg), 1)
    padded = np.pad(smooth, half, constant_values=-1.0)
    local_max = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1).max(axis=1)
    peaks = np.flatnonzero((smooth >= local_max) & (smooth > 0))
    if len(peaks):  # plateaus give runs of equal bins: keep one per run
        peaks = peaks[np.concatenate([[True], np.diff(peaks) > half])]
    if len(peaks) < n_rings:
        return None, np.zeros(0)
    top = np.sort(peaks[np.argsort(smooth[peaks])[::-1][:n_rings]])
    centres = 0.5 * (edges[top] + edges[top + 1])
    ring = np.searchsorted(0.5 * (centres[1:] + centres[:-1]), elev).astype(np.int16)
    if np.mean(np.abs(elev - centres[ring]) <= tolerance_deg) < 0.9:
        return None, centres
    return ring, centres


def decode_pointcloud2(msg, topic: str = "lidar", options: CloudOptions | None = None) -> LidarScan:
    """Decode a deserialized sensor_msgs/PointCloud2 into a LidarScan (see module docstring)."""
    opts = options or CloudOptions()
    arr = cloud_array(msg)
    names = arr.dtype.names or ()
    for c in "xyz":
        if c not in names:
            raise DataError(f"PointCloud2 has no {c!r} field (fields: {list(names)})", topic,
                            "lvio needs x, y, z coordinates")
    header_stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    # one contiguous column per coordinate: tests and copies on strided (N, 3) views are ~3x slower
    x, y, z = (np.ascontiguousarray(arr[c], dtype=np.float32) for c in "xyz")
    n_raw = int(arr.size)
    valid = (x != 0) | (y != 0) | (z != 0)  # all three exactly 0: the driver's "no return"
    if not (np.isfinite(x).all() and np.isfinite(y).all() and np.isfinite(z).all()):
        valid &= np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    n_invalid = n_raw - int(np.count_nonzero(valid))
    pts = arr[valid] if n_invalid else arr
    if n_invalid:
        x, y, z = x[valid], y[valid], z[valid]
    xyz = np.stack([x, y, z], axis=1)
    del x, y, z, valid  # freed before the other columns are allocated: they reuse the memory (fewer page faults)
    if "intensity" in names:
        intensity = pts["intensity"].astype(np.float32)
    elif "reflectivity" in names:
        intensity = pts["reflectivity"].astype(np.float32)
    else:
        intensity = np.zeros(pts.size, np.float32)
    meta: dict = {"n_raw": n_raw, "n_invalid": n_invalid, "header_stamp": header_stamp, "notes": []}

    tfield = find_time_field(names)
    t_offset, stamp = None, header_stamp
    if tfield is not None:
        info = infer_time_offsets(pts[tfield], tfield, header_stamp, opts.sweep_span_s)
        t_offset, stamp = info.t_offset, info.stamp
        meta.update(time_field=tfield, time_unit=info.unit, time_absolute=info.absolute)
        if info.note:
            meta["notes"].append(info.note)
    else:
        meta.update(time_field=None, time_unit="none", time_absolute=False)

    rfield = next((r for r in RING_FIELDS if r in names), None)
    if rfield is not None:
        ring = pts[rfield].astype(np.int16)
        meta["ring_source"] = "field"
    else:
        ring, centres = rings_from_elevation(xyz, opts.n_rings, opts.ring_tolerance_deg)
        meta["ring_source"] = "elevation" if ring is not None else "none"
        if ring is not None:
            meta["ring_elevation_deg"] = np.round(centres, 2).tolist()
    return LidarScan(stamp=float(stamp), xyz=xyz, intensity=intensity, ring=ring, t_offset=t_offset,
                     topic=topic, frame_id=str(msg.header.frame_id), meta=meta)


def structured_cloud(scan: LidarScan, padded: bool = False) -> np.ndarray:
    """LidarScan -> structured array in the velodyne_pointcloud layout.

    Packed (``padded=False``, point_step 22, velodyne_pointcloud's ``PointcloudXYZIRT``):
    x 0, y 4, z 8, intensity 12 (float32), ring 16 (uint16), time 18 (float32 s since the
    stamp). ``padded=True`` gives PCL's 32-byte ``PointXYZIRT`` (intensity 16, ring 20, time 24).
    ring/time are left out when the scan has none.
    """
    names, formats, offsets = ["x", "y", "z"], ["<f4"] * 3, [0, 4, 8]
    off = 16 if padded else 12
    names.append("intensity"), formats.append("<f4"), offsets.append(off)
    off += 4
    if scan.ring is not None:
        names.append("ring"), formats.append("<u2"), offsets.append(off)
        off += 2 if not padded else 4
    if scan.t_offset is not None:
        names.append("time"), formats.append("<f4"), offsets.append(off)
        off += 4
    itemsize = 32 if padded else off
    arr = np.zeros(len(scan), dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets,
                                              "itemsize": itemsize}))
    arr["x"], arr["y"], arr["z"] = scan.xyz[:, 0], scan.xyz[:, 1], scan.xyz[:, 2]
    arr["intensity"] = scan.intensity
    if scan.ring is not None:
        arr["ring"] = scan.ring
    if scan.t_offset is not None:
        arr["time"] = scan.t_offset
    return arr


def pointfields(dtype: np.dtype) -> list[tuple[str, int, int, int]]:
    """(name, offset, datatype code, count) for each field of a structured dtype."""
    out = []
    for name in dtype.names:
        fdt, off = dtype.fields[name][:2]
        base, count = (fdt.subdtype[0], int(np.prod(fdt.subdtype[1]))) if fdt.subdtype else (fdt, 1)
        code = POINTFIELD_CODES.get(base.kind + str(base.itemsize))
        if code is None:
            raise DataError(f"field {name!r} has dtype {base} which PointCloud2 cannot hold", "write_cloud")
        out.append((name, int(off), code, count))
    return out
