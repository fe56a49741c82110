"""Import open3d with its system dependency satisfied.

open3d's wheels link against ``libusb-1.0.so.0``, which minimal machines lack
(REFERENCES.md §6). The ``libusb-package`` wheel ships that library; we preload it with
``RTLD_GLOBAL`` before importing open3d so no system package is needed. Use
``from lvio._open3d import o3d`` everywhere instead of ``import open3d``.
"""

from __future__ import annotations

import ctypes
import os


def _preload_libusb() -> None:
    try:
        ctypes.CDLL("libusb-1.0.so.0", mode=ctypes.RTLD_GLOBAL)
        return  # the system has it
    except OSError:
        pass
    try:
        import libusb_package
    except ImportError:  # pragma: no cover - dependency of lvio
        return
    path = libusb_package.get_library_path()
    if path and os.path.exists(path):
        ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)


_preload_libusb()

import open3d as o3d  # noqa: E402

__all__ = ["o3d"]
