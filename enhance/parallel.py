"""One worker thread for the per-pixel (2-D) gamma: row bands of its per-pixel passes, and small
jobs run beside the caller's own work.

The small-image steps of the 2-D gamma (frame statistics, the illumination map, the exposure
solve) are serial Python + OpenCV calls, and its interpolation pass is a chain of short OpenCV
calls. Every OpenCV call releases the GIL, so a second Python thread runs them on the second core:
:func:`run_rows` splits a pixel-wise pass into two row bands (the result does not depend on the
split, tested), :func:`spawn` starts an independent job. Both follow ``cv2.getNumThreads()`` (1:
everything in the caller's thread). Single whole-image calls that OpenCV 5 already spreads over its
own pool (``cv2.LUT``, 8-bit arithmetic) are not split: on the default's global-curve path and the
temporal denoise, two bands measured slower (1280x720, load ~2: ``cv2.LUT`` 0.12 ms as one call,
0.20 ms on two bands), and the default does not use this module.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Generic, TypeVar

import cv2

MIN_PIXELS = 1 << 17  # smaller images: one band (a thread hand-off costs ~20-70 us)

T = TypeVar("T")
_NAME = "lvio-enhance"
_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=_NAME)
        return _pool


def _in_worker() -> bool:
    return threading.current_thread().name.startswith(_NAME)


class _Done(Generic[T]):
    """An already computed result with a Future's ``result()``."""

    def __init__(self, value: T):
        self._value = value

    def result(self) -> T:
        return self._value


def spawn(fn: Callable[[], T]) -> Future[T] | _Done[T]:
    """Start ``fn()`` in the worker thread (``.result()`` waits for it and re-raises its error); with
    one OpenCV thread, or when called from the worker itself, run it now."""
    if cv2.getNumThreads() <= 1 or _in_worker():
        return _Done(fn())
    return _executor().submit(fn)


def n_bands(h: int, w: int) -> int:
    """2 bands for a large image when OpenCV may use more than one thread, else 1."""
    return 2 if h * w >= MIN_PIXELS and h >= 2 and cv2.getNumThreads() > 1 else 1


def run_rows(fn: Callable[[slice], None], h: int, w: int) -> None:
    """Call ``fn(rows)`` on row bands that cover ``0..h``: the upper band in the worker thread, the
    lower one in the caller's thread. ``fn`` must only touch its own rows of its outputs."""
    if n_bands(h, w) == 1 or _in_worker():
        fn(slice(0, h))
        return
    mid = h // 2
    job = _executor().submit(fn, slice(0, mid))
    try:
        fn(slice(mid, h))
    finally:
        job.result()  # re-raises the worker's exception, if any
