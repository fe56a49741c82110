"""The contract every loader fulfils.

A :class:`Dataset` is a log of time-stamped measurements from up to three sensors. It yields a
single time-ordered stream of :mod:`lvio.records` (``ImuBatch``, ``LidarScan``, ``Image``),
can start that stream at any time (real seeking, not skip-and-discard where the format allows
an index), and says what it holds (sensors, time range, per-topic counts).
"""

from __future__ import annotations

import heapq
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from lvio.calibration import Calibration
from lvio.records import Measurement, SensorKind


@dataclass
class TopicInfo:
    """What one topic (or sensor stream) of a log holds."""

    topic: str
    kind: SensorKind
    msgtype: str
    count: int
    t_start: float
    t_end: float
    notes: dict = field(default_factory=dict)

    @property
    def rate_hz(self) -> float:
        span = self.t_end - self.t_start
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


@runtime_checkable
class Dataset(Protocol):
    """A log lvio can run on (bags, EuRoC folders, pcaps, the simulator)."""

    name: str

    @property
    def sensors(self) -> set[SensorKind]:
        """Which sensor kinds the log has."""
        ...

    @property
    def time_range(self) -> tuple[float, float]:
        """(first, last) measurement time in seconds."""
        ...

    @property
    def calibration(self) -> Calibration | None:
        """Calibration that came with the log (EuRoC, simulator), else None."""
        ...

    def topics(self) -> dict[str, TopicInfo]:
        """Per-topic type, counts and time span."""
        ...

    def read(
        self, start: float | None = None, end: float | None = None, kinds: Iterable[SensorKind] | None = None
    ) -> Iterator[Measurement]:
        """Time-ordered measurements with start <= stamp < end, optionally only some sensor kinds."""
        ...

    def __iter__(self) -> Iterator[Measurement]:
        """The whole log, time-ordered (same as ``read()``)."""
        ...


def counts(ds: Dataset) -> dict[str, int]:
    """Per-topic message counts."""
    return {name: info.count for name, info in ds.topics().items()}


def merge_streams(streams: Iterable[Iterator[Measurement]]) -> Iterator[Measurement]:
    """Merge already time-ordered streams into one, ordered by ``stamp`` (stable on ties)."""
    return heapq.merge(*streams, key=lambda m: m.stamp)
