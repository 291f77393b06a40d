"""Atomic file writes: a file appears whole or not at all, so a reader (or a crash) never leaves
a partial one.  Every writer of the package goes through :func:`replacing`."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def replacing(path: Path, suffix: str = ".tmp") -> Iterator[Path]:
    """A temporary sibling of ``path`` (``path`` + ``suffix``) to write; when the block ends
    normally it replaces ``path`` (:func:`os.replace`), otherwise it is removed.  Writers that
    pick the format from the file name need a ``suffix`` ending in theirs (``.tmp.npy``)."""
    path = Path(path)
    tmp = path.with_name(path.name + suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with replacing(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with replacing(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
