"""Checks of output paths before any work: an output never replaces an input, and is writable where it is named.

Outputs are named by the setting that gives them (``--json``, ``outputs/benchmark.md``) so that a refusal says
which one to change. Paths are compared after resolving symbolic links and ``..``; an existing output is also
compared by file identity (a hard link to an input is that input).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from gsff_plugin.errors import InvalidConfigError


def _same_file(a: Path, b: Path) -> bool:
    return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))


def _existing_ancestor(path: Path) -> Path:
    for parent in path.absolute().parents:
        if parent.exists():
            return parent
    return Path(path.absolute().anchor)


def check_output_file(what: str, path: str | Path) -> None:
    """InvalidConfigError unless ``path`` can be written as a file: not a folder, not under a regular file, and
    its nearest existing folder writable."""
    path = Path(path)
    if path.is_dir():
        raise InvalidConfigError(f"{what} {path}: is a folder; give a file name, e.g. {path / 'out'}")
    ancestor = _existing_ancestor(path)
    if not ancestor.is_dir():
        raise InvalidConfigError(f"{what} {path}: {ancestor} is a file, not a folder; give an output under a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InvalidConfigError(
            f"{what} {path}: cannot write in {ancestor} (permission denied); choose another output"
        )


def check_outputs(outputs: Iterable[tuple[str, str | Path]], inputs: Iterable[tuple[str, str | Path]]) -> None:
    """Refuse, with InvalidConfigError, outputs that would replace an input or each other, or cannot be written.

    ``outputs`` and ``inputs`` are ``(setting, path)`` pairs, e.g. ``("--json", path)``. An output may not be an
    input file, nor an existing file directly in an input folder (``images.bin`` of a COLMAP model given as
    ``--gt``); two outputs may not be the same file; each must pass :func:`check_output_file`.
    """
    named = []
    inputs = [(what, Path(source)) for what, source in inputs]
    for what, out in outputs:
        out = Path(out)
        for other_what, other in named:
            if _same_file(out, other):
                raise InvalidConfigError(f"{what} {out} is also {other_what}; give the outputs different names")
        for in_what, source in inputs:
            inside = source.is_dir() and out.exists() and out.resolve().parent == source.resolve()
            if inside or _same_file(out, source):
                raise InvalidConfigError(
                    f"{what} {out} would overwrite the input {in_what} {source}; write the output elsewhere"
                )
        check_output_file(what, out)
        named.append((what, out))
