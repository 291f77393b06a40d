"""Batch processing: ``lgu-recon batch MANIFEST --out DIR`` (see :mod:`lgu_recon.batch.runner`).

Every sequence of a manifest (:mod:`lgu_recon.batch.manifest`) runs in its own process, with
its own log and status record; reruns skip what finished and redo what did not; ``--ray``
(:mod:`lgu_recon.batch.ray_backend`) runs the sequences as Ray tasks instead.
"""

from .manifest import BatchDefaults, Entry, ManifestError, load_manifest
from .runner import BatchOptions, Record, run_batch, run_flags

__all__ = ["BatchDefaults", "BatchOptions", "Entry", "ManifestError", "Record", "load_manifest",
           "run_batch", "run_flags"]
