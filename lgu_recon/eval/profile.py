"""Time, throughput and peak memory of a run's stages: report.json's ``profile`` and the log's
last line.

A stage may run several times (the SLAM's stages once per segment); its record adds the times
and frame counts and keeps the largest peak.  Peak memory per stage is the largest resident set
size sampled every :data:`SAMPLE_S` seconds while the stage runs (a thread reads
``/proc/self/statm``), so a spike shorter than that can be missed; where the file does not exist
the figure is None.  The process's own peak (``ru_maxrss``, which the kernel updates lazily, so a
sample can exceed it by a little) is never reset: resetting it (``/proc/self/clear_refs``) would also hide it from whoever waits for
the process, such as the benchmark's wrapper.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

SAMPLE_S = 0.02
"""Seconds between two samples of the resident set size."""

STATM = "/proc/self/statm"


def rss_mb() -> float | None:
    """The process's resident set size now (MB), or None where ``/proc`` cannot tell."""
    try:
        with open(STATM) as f:
            pages = int(f.read().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


class _Sampler:
    """The largest ``rss()`` seen from :meth:`start` to :meth:`stop`, sampled by a thread."""

    def __init__(self, interval: float, rss: Callable[[], float | None]):
        self.interval = interval
        self.rss = rss
        self.peak = rss()
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def _sample(self) -> None:
        now = self.rss()
        if now is not None:
            self.peak = now if self.peak is None else max(self.peak, now)

    def _run(self) -> None:
        while not self._done.wait(self.interval):
            self._sample()

    def start(self) -> None:
        if self.peak is not None:
            self._thread.start()

    def stop(self) -> float | None:
        self._done.set()
        if self._thread.is_alive():
            self._thread.join()
        self._sample()
        return self.peak


@dataclass
class StageRecord:
    """One stage's totals: ``seconds``, ``frames`` it handled, ``peak_rss_mb`` (None: unknown)."""

    seconds: float = 0.0
    frames: int = 0
    peak_rss_mb: float | None = None

    def to_dict(self) -> dict:
        fps = self.frames / self.seconds if self.frames and self.seconds > 0 else None
        return {"seconds": round(self.seconds, 3), "frames": self.frames,
                "frames_per_second": None if fps is None else round(fps, 2),
                "peak_rss_mb": None if self.peak_rss_mb is None else round(self.peak_rss_mb, 1)}


class StageMeter:
    """Records stages in the order they first run (see the module docstring); ``rss`` reads the
    resident set size (MB, None: unknown)."""

    def __init__(self, interval: float = SAMPLE_S, rss: Callable[[], float | None] = rss_mb):
        self.interval = interval
        self.rss = rss
        self.records: dict[str, StageRecord] = {}

    @contextmanager
    def stage(self, name: str, frames: int = 0) -> Iterator[StageRecord]:
        """Time the block as stage ``name`` that handles ``frames`` frames (more can be added
        to the yielded record's ``frames`` inside the block, when the count is known only there)."""
        record = self.records.setdefault(name, StageRecord())
        record.frames += frames
        sampler = _Sampler(self.interval, self.rss)
        sampler.start()
        t = time.perf_counter()
        try:
            yield record
        finally:
            record.seconds += time.perf_counter() - t
            peak = sampler.stop()
            if peak is not None:
                record.peak_rss_mb = peak if record.peak_rss_mb is None else max(record.peak_rss_mb, peak)

    def seconds(self) -> dict[str, float]:
        """``{stage: seconds}``."""
        return {name: r.seconds for name, r in self.records.items()}

    def peak_rss_mb(self) -> float | None:
        """The largest sampled resident set size over all stages (MB), None if none was sampled."""
        peaks = [r.peak_rss_mb for r in self.records.values() if r.peak_rss_mb is not None]
        return max(peaks, default=None)

    def to_dict(self) -> dict:
        """``{stage: {seconds, frames, frames_per_second, peak_rss_mb}}`` for report.json."""
        return {name: r.to_dict() for name, r in self.records.items()}

    def summary(self) -> str:
        """One line: each stage's time, frames per second and peak memory."""
        parts = []
        for name, r in self.records.items():
            d = r.to_dict()
            extra = [f"{d['frames_per_second']:g} frames/s"] if d["frames_per_second"] else []
            if d["peak_rss_mb"] is not None:
                extra.append(f"peak {d['peak_rss_mb']:.0f} MB")
            parts.append(f"{name} {r.seconds:.1f} s" + (f" ({', '.join(extra)})" if extra else ""))
        return "profile: " + "; ".join(parts)
