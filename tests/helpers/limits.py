"""Time limits that only end a hang.

No test measures speed: a subprocess or a wait loop gets ``HANG_TIMEOUT_S``, far beyond what its
work takes on a loaded 2-core machine (each use says how long that is), so that a deadlock fails
the run in bounded time instead of stalling CI.
"""

HANG_TIMEOUT_S = 1800
