"""A text file written one line at a time, every line whole on disk before the next (a batch's running output).

Each ``append`` is a single ``os.write`` of the complete line to a file opened ``O_APPEND``, then ``os.fsync``:
a batch stopped at any point (Ctrl-C, an exception, a killed process between two lines, a power cut after the
fsync) leaves every finished line and no partial one. A rename per checkpoint would rewrite the whole file at
each line; one fsync costs about a millisecond, beside seconds per query.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import GSFFError


class LineLog:
    """Lines appended to ``path`` (created, or emptied if it exists, or with ``keep`` continued after its lines)
    until ``close``; a context manager."""

    def __init__(self, path: str | Path, keep: bool = False) -> None:
        self.path = Path(path)
        self.lines = 0
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | (0 if keep else os.O_TRUNC)
            self._fd = os.open(self.path, flags, 0o644)
        except OSError as error:
            raise GSFFError(f"{self.path}: cannot write ({error.strerror}); choose a writable output") from error

    def append(self, line: str) -> None:
        """Write ``line`` (no newline in it) plus a newline, whole, and flush it to disk."""
        data = (line + "\n").encode("utf-8")
        try:
            written = os.write(self._fd, data)
            if written != len(data):
                os.ftruncate(self._fd, os.lseek(self._fd, 0, os.SEEK_END) - written)
                raise OSError(28, "short write (disk full?)")
            os.fsync(self._fd)
        except OSError as error:
            raise GSFFError(f"{self.path}: cannot write line {self.lines + 1} ({error.strerror}); the "
                            f"{self.lines} lines before it are kept") from error
        self.lines += 1

    def close(self) -> None:
        os.close(self._fd)

    def __enter__(self) -> LineLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
