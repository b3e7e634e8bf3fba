"""The process's memory as Linux reports it (``/proc/self/status``): resident set and its high-water mark."""

from __future__ import annotations

import re
from pathlib import Path

from .errors import InputFileError

STATUS = Path("/proc/self/status")


def resident_kib(field: str = "VmRSS") -> int:
    """KiB of ``field`` of ``/proc/self/status``: ``VmRSS`` (resident now) or ``VmHWM`` (its peak since the
    process started or since ``reset_peak``). InputFileError where the file or the field is missing (not Linux)."""
    try:
        found = re.search(rf"^{field}:\s+(\d+) kB", STATUS.read_text(), re.MULTILINE)
    except OSError as error:
        raise InputFileError(f"{STATUS}: cannot read the process memory ({error}); it needs Linux") from error
    if found is None:
        raise InputFileError(f"{STATUS}: no {field} line; expected a Linux kernel's process status")
    return int(found.group(1))


def reset_peak() -> None:
    """Set ``VmHWM`` to the current resident set (Linux ``clear_refs`` 5)."""
    Path("/proc/self/clear_refs").write_text("5")
