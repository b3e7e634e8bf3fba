"""What an input path is, before it is opened: a regular file, or one clear error naming what it is instead.

Opening a named pipe blocks, a device such as /dev/zero reads without end, and a symlink loop raises a bare
``RuntimeError`` from ``pathlib``; ``regular_file`` names each of them before any read.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from gsff_plugin.errors import InputFileError

_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISFIFO, "a named pipe"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def regular_file(path: str | Path, what: str) -> Path:
    """``path`` when it is (or links to) a regular file; else InputFileError "``path``: <kind>, not <what>"
    where kind is missing, a symlink loop, a folder, a named pipe, a device or a socket."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        kind = "a dangling symbolic link" if path.is_symlink() else "no such file"
        raise InputFileError(f"{path}: {kind}; expected {what}") from None
    except OSError as error:
        kind = "a symbolic link loop" if error.errno == errno.ELOOP else f"unreadable ({error.strerror})"
        raise InputFileError(f"{path}: {kind}; expected {what}") from None
    for test, kind in _KINDS:
        if test(mode):
            raise InputFileError(f"{path}: {kind}, not {what}")
    return path
