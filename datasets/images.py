"""sensor_msgs/Image and CompressedImage -> :class:`~lvio.records.Image`.

Output encodings are ``mono8``, ``mono16`` or ``bgr8`` (OpenCV's channel order): rgb8/rgba8/bgra8
and Bayer mosaics (rggb/bggr/gbrg/grbg, demosaiced with ``cv2.cvtColor``) become bgr8. Rows
padded beyond ``width * channels`` (``step``) are cropped; big-endian mono16 is byte-swapped.
CompressedImage payloads (JPEG/PNG) are decoded with ``cv2.imdecode``. Arrays are writable
copies, never views of the message buffer.

Reduced decoding (:class:`ImageDecode`, ``reduce`` = 2, 4 or 8): JPEG in ``gray``/``color`` mode is
scaled inside libjpeg-turbo (``cv2.IMREAD_REDUCED_*``: the IDCT outputs 8/s x 8/s pixels per 8x8
block, skipping the full-size IDCT and colour upsampling; output ceil(W/s) x ceil(H/s)); every
other image (raw, PNG, ``unchanged`` JPEG) is decoded at full size and averaged over s x s blocks
(``cv2.resize`` INTER_AREA, edge-replicated up to a multiple of s, same output size). Both keep the
exact pixel-grid relation u_full = s * (u + 0.5) - 0.5, which
:meth:`lvio.calibration.CameraModel.scaled` turns into intrinsics; ``Image.reduction`` records s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from lvio.errors import ConfigError, DataError
from lvio.records import Image

# encoding -> (numpy dtype, channels, cv2 conversion to the output or None, output encoding)
RAW_ENCODINGS: dict[str, tuple[str, int, int | None, str]] = {
    "mono8": ("u1", 1, None, "mono8"),
    "8uc1": ("u1", 1, None, "mono8"),
    "mono16": ("u2", 1, None, "mono16"),
    "16uc1": ("u2", 1, None, "mono16"),
    "bgr8": ("u1", 3, None, "bgr8"),
    "8uc3": ("u1", 3, None, "bgr8"),
    "rgb8": ("u1", 3, cv2.COLOR_RGB2BGR, "bgr8"),
    "rgba8": ("u1", 4, cv2.COLOR_RGBA2BGR, "bgr8"),
    "bgra8": ("u1", 4, cv2.COLOR_BGRA2BGR, "bgr8"),
    # ROS names the mosaic by its first 2x2 block; OpenCV names it by the 2nd row's middle pair.
    "bayer_rggb8": ("u1", 1, cv2.COLOR_BayerBG2BGR, "bgr8"),
    "bayer_bggr8": ("u1", 1, cv2.COLOR_BayerRG2BGR, "bgr8"),
    "bayer_gbrg8": ("u1", 1, cv2.COLOR_BayerGR2BGR, "bgr8"),
    "bayer_grbg8": ("u1", 1, cv2.COLOR_BayerGB2BGR, "bgr8"),
}

ImageMode = Literal["unchanged", "gray", "color"]
_IMREAD = {"unchanged": cv2.IMREAD_UNCHANGED, "gray": cv2.IMREAD_GRAYSCALE, "color": cv2.IMREAD_COLOR}
REDUCTIONS = (1, 2, 4, 8)
# (mode, reduction) -> imdecode flag that scales inside the JPEG decoder
_IMREAD_REDUCED = {("gray", 2): cv2.IMREAD_REDUCED_GRAYSCALE_2, ("gray", 4): cv2.IMREAD_REDUCED_GRAYSCALE_4,
                   ("gray", 8): cv2.IMREAD_REDUCED_GRAYSCALE_8, ("color", 2): cv2.IMREAD_REDUCED_COLOR_2,
                   ("color", 4): cv2.IMREAD_REDUCED_COLOR_4, ("color", 8): cv2.IMREAD_REDUCED_COLOR_8}


@dataclass(frozen=True)
class ImageDecode:
    """How camera frames are decoded: ``mode`` (``unchanged`` keeps the stored channels, ``gray``
    gives mono8/mono16, ``color`` bgr8) and ``reduce``, a power-of-two size reduction (1, 2, 4, 8;
    see the module docstring). The visual front end tracks on ``ImageDecode("gray", 2)``."""

    mode: ImageMode = "unchanged"
    reduce: int = 1

    def __post_init__(self) -> None:
        if self.mode not in _IMREAD:
            raise ConfigError(f"unknown image mode {self.mode!r}", "image_mode", f"use one of {sorted(_IMREAD)}")
        if self.reduce not in REDUCTIONS:
            raise ConfigError(f"image reduction {self.reduce!r} is not one of {list(REDUCTIONS)}", "image_reduce",
                              "use 1 (full size), 2, 4 or 8")


def _decode_options(mode: ImageMode | ImageDecode, reduce: int) -> ImageDecode:
    return mode if isinstance(mode, ImageDecode) else ImageDecode(mode, int(reduce))


def reduce_image(arr: np.ndarray, s: int) -> np.ndarray:
    """Average s x s pixel blocks (INTER_AREA); sizes not divisible by s are edge-replicated up to
    a multiple of s first, so the output is ceil(H/s) x ceil(W/s) like libjpeg's scaled IDCT."""
    if s == 1:
        return arr
    h, w = arr.shape[:2]
    ph, pw = -h % s, -w % s
    if ph or pw:
        arr = cv2.copyMakeBorder(arr, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    return cv2.resize(arr, ((w + pw) // s, (h + ph) // s), interpolation=cv2.INTER_AREA)


def _stamp(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def _to_mode(arr: np.ndarray, encoding: str, mode: ImageMode) -> tuple[np.ndarray, str]:
    if mode == "gray" and arr.ndim == 3:
        return cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY), "mono8"
    if mode == "color" and arr.ndim == 2:
        if arr.dtype != np.uint8:
            arr = (arr >> 8).astype(np.uint8)
        return cv2.cvtColor(arr, cv2.COLOR_GRAY2BGR), "bgr8"
    return arr, encoding


def decode_raw_image(msg, topic: str = "camera", mode: ImageMode | ImageDecode = "unchanged",
                     reduce: int = 1) -> Image:
    """Decode a deserialized sensor_msgs/Image (see module docstring for encodings and reduction)."""
    opts = _decode_options(mode, reduce)
    enc = str(msg.encoding).lower()
    spec = RAW_ENCODINGS.get(enc)
    if spec is None:
        raise DataError(f"unsupported image encoding {msg.encoding!r}", topic,
                        f"supported: {sorted(k for k in RAW_ENCODINGS if not k[0].isdigit())}")
    base, ch, conv, out_enc = spec
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(base).itemsize
    row = w * ch * itemsize
    step = step or row
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row or data.size < step * (h - 1) + row or h * w == 0:
        raise DataError(f"{enc} image {w}x{h} (step {msg.step}) needs {step * h} bytes, message has {data.size}",
                        topic, "the message is truncated or its width/height/step are wrong")
    rows = data[: step * h].reshape(h, step)[:, :row] if data.size >= step * h else \
        np.lib.stride_tricks.as_strided(data, (h, row), (step, 1))
    order = ">" if msg.is_bigendian else "<"
    arr = np.ascontiguousarray(rows).view(order + base).reshape((h, w) if ch == 1 else (h, w, ch))
    if arr.dtype.byteorder == ">":
        arr = arr.astype("<" + base)
    arr = cv2.cvtColor(arr, conv) if conv is not None else arr.copy()
    arr, out_enc = _to_mode(arr, out_enc, opts.mode)
    return Image(stamp=_stamp(msg), array=reduce_image(arr, opts.reduce), encoding=out_enc, topic=topic,
                 frame_id=str(msg.header.frame_id), reduction=opts.reduce)


def decode_buffer(buf: np.ndarray, opts: ImageDecode) -> np.ndarray | None:
    """JPEG/PNG bytes -> array (mono or bgr8, alpha dropped), reduced as ``opts`` says; None when
    OpenCV cannot decode them. cv2.imdecode releases the GIL, so threads decode in parallel."""
    in_decoder = opts.reduce > 1 and opts.mode != "unchanged" and buf.size > 2 and buf[0] == 0xFF and buf[1] == 0xD8
    arr = cv2.imdecode(buf, _IMREAD_REDUCED[opts.mode, opts.reduce] if in_decoder else _IMREAD[opts.mode]) \
        if buf.size else None
    if arr is None:
        return None
    if arr.ndim == 3 and arr.shape[2] == 4:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGRA2BGR)
    return arr if in_decoder else reduce_image(arr, opts.reduce)


def decode_compressed_image(msg, topic: str = "camera", mode: ImageMode | ImageDecode = "unchanged",
                            reduce: int = 1) -> Image:
    """Decode a deserialized sensor_msgs/CompressedImage (JPEG or PNG) with cv2.imdecode; a JPEG in
    gray/color mode is reduced inside the decoder (see the module docstring)."""
    opts = _decode_options(mode, reduce)
    fmt = str(msg.format).lower()
    if "compresseddepth" in fmt:
        raise DataError(f"compressedDepth images are not supported (format {msg.format!r})", topic,
                        "record the colour/mono camera topic")
    buf = np.asarray(msg.data, dtype=np.uint8)
    arr = decode_buffer(buf, opts)
    if arr is None:
        raise DataError(f"could not decode {buf.size}-byte compressed image (format {msg.format!r})", topic,
                        "expected JPEG or PNG data")
    enc = "bgr8" if arr.ndim == 3 else ("mono16" if arr.dtype == np.uint16 else "mono8")
    return Image(stamp=_stamp(msg), array=arr, encoding=enc, topic=topic, frame_id=str(msg.header.frame_id),
                 reduction=opts.reduce)


def encode_compressed(arr: np.ndarray, image_format: Literal["jpeg", "png"] = "jpeg",
                      jpeg_quality: int = 90) -> tuple[str, np.ndarray]:
    """(format string, bytes) for a CompressedImage. 16-bit images cannot be JPEG: they go as PNG."""
    if image_format == "jpeg" and arr.dtype == np.uint8:
        ok, buf = cv2.imencode(".jpg", arr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        fmt = "jpeg"
    else:
        ok, buf = cv2.imencode(".png", arr)
        fmt = "png"
    if not ok:
        raise DataError(f"OpenCV could not encode a {arr.shape} {arr.dtype} image as {fmt}", "write_bag")
    return fmt, buf.reshape(-1)


def raw_layout(img: Image) -> tuple[str, int, int, int, np.ndarray]:
    """(encoding, height, width, step, bytes) to put an Image into a sensor_msgs/Image as-is."""
    arr = np.ascontiguousarray(img.array)
    enc = img.encoding.lower()
    spec = RAW_ENCODINGS.get(enc)
    if spec is None:
        raise DataError(f"cannot write image encoding {img.encoding!r}", "write_bag",
                        f"use one of {sorted(RAW_ENCODINGS)}")
    base, ch, _, _ = spec
    want = (arr.shape[0], arr.shape[1]) + ((ch,) if ch > 1 else ())
    if arr.shape != want or arr.dtype != np.dtype(base):
        raise DataError(f"{enc} needs a {base} array of shape HxW{f'x{ch}' if ch > 1 else ''}, got "
                        f"{arr.dtype} {arr.shape}", "write_bag")
    h, w = arr.shape[:2]
    step = w * ch * arr.dtype.itemsize
    return enc, h, w, step, arr.astype("<" + base, copy=False).view(np.uint8).reshape(-1)
