"""Render LiDAR scans and camera frames in worker processes, in time order, with bounded prefetch.

open3d's ``cast_rays`` holds the GIL and runs on one core here, so ``SimDataset(workers=N)`` spreads
scans and frames over N *spawned* processes (each rebuilds the same deterministic scene from the
config; no fork after threads). Results are identical to the serial path: every scan/frame draws
its noise from a generator keyed by (seed, sensor, index).
"""

from __future__ import annotations

import multiprocessing as mp
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor

from lvio.datasets.sim.presets import SimConfig

_DS = None


def _init(cfg: SimConfig) -> None:
    global _DS
    from lvio.datasets.sim.dataset import SimDataset

    _DS = SimDataset(cfg, cache=0)


def _render(kind: str, k: int):
    if kind == "lidar":
        return _DS.lidar.scan(k), None
    img = _DS.camera.frame(k)
    return img, _DS.camera.info.pop(k)


class RenderPool:
    """A pool of ``workers`` processes that render (kind, index) jobs for one config."""

    def __init__(self, cfg: SimConfig, workers: int):
        self.workers = workers
        self._pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init,
                                         initargs=(cfg,))

    def ordered(self, jobs: list[tuple[str, int]], on_info=None, window: int | None = None) -> Iterator:
        """Yield the rendered records of ``jobs`` in order, keeping at most ``window`` in flight."""
        window = window or 4 * self.workers
        pending: deque = deque()
        it = iter(jobs)
        for job in it:
            pending.append(self._pool.submit(_render, *job))
            if len(pending) >= window:
                break
        while pending:
            rec, info = pending.popleft().result()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(self._pool.submit(_render, *nxt))
            if info is not None and on_info is not None:
                on_info(info)
            yield rec

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
