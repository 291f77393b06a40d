"""The one timing rule of the benchmark scripts: best wall time over repeated calls."""

from __future__ import annotations

import time
from collections.abc import Callable


def best_ms(fn: Callable[[], object], reps: int, *, warmup: int = 1,
            sync: Callable[[], None] | None = None) -> float:
    """Best wall time in milliseconds of ``reps`` calls of ``fn`` after ``warmup`` untimed ones.

    ``sync`` (e.g. ``torch.cuda.synchronize``) runs before and after every timed call, so that
    asynchronous device work is inside the measurement.
    """
    for _ in range(warmup):
        fn()
    if sync is not None:
        sync()
    best = float("inf")
    for _ in range(max(reps, 1)):
        if sync is not None:
            sync()
        t = time.perf_counter()
        fn()
        if sync is not None:
            sync()
        best = min(best, time.perf_counter() - t)
    return best * 1e3
