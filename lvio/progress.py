"""Progress bars with rate and real-time factor (tqdm on stderr; silent when not a TTY in CI)."""

from __future__ import annotations

import os
import sys
import time

from tqdm import tqdm


class Progress:
    """Progress over log time: ``update(t_log)`` with the current log time in seconds.

    Shows items/s and the real-time factor (log seconds processed per wall second).
    """

    def __init__(self, t_start: float, t_end: float, desc: str = "lvio", unit: str = "msg",
                 disable: bool | None = None):
        if disable is None:
            disable = not sys.stderr.isatty() or bool(os.environ.get("LVIO_NO_PROGRESS"))
        self.t_start, self.t_end = t_start, t_end
        self.count = 0
        self._unit = unit
        self.wall0 = time.perf_counter()
        self.bar = tqdm(total=max(t_end - t_start, 1e-9), desc=desc, unit="s(log)", disable=disable,
                        bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} s {postfix}", file=sys.stderr)
        self._last = t_start

    @property
    def realtime_factor(self) -> float:
        wall = time.perf_counter() - self.wall0
        return (self._last - self.t_start) / wall if wall > 0 else 0.0

    def update(self, t_log: float, n: int = 1) -> None:
        self.count += n
        t_log = min(max(t_log, self.t_start), self.t_end)
        if t_log > self._last:
            self.bar.update(t_log - self._last)
            self._last = t_log
        wall = time.perf_counter() - self.wall0
        if wall > 0 and self.count % 10 == 0:
            self.bar.set_postfix_str(f"{self.count / wall:.1f} {self._unit}/s, "
                                     f"{self.realtime_factor:.2f}x realtime")

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
