"""Batch processing: ``lgu-recon batch MANIFEST --out DIR`` (see :mod:`lgu_recon.batch.runner`).

Every sequence of a manifest (:mod:`lgu_recon.batch.manifest`) runs in its own process, with
its own log and status record; reruns skip what finished and redo what did not; ``--ray``
(:mod:`lgu_recon.batch.ray_backend`) runs the sequences as Ray tasks instead.
"""

from ..config.options import BatchOptions
from .manifest import BatchDefaults, Entry, ManifestError, load_manifest
from .jobs import Record
from .plan import run_flags
from .runner import run_batch

__all__ = ["BatchDefaults", "BatchOptions", "Entry", "ManifestError", "Record", "load_manifest",
           "run_batch", "run_flags"]
