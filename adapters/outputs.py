"""Checks of an output path before any work: a build, a demo or a synthetic scene fails in seconds, not after.

``check_output`` refuses (with the reason and the fix): a dangling symbolic link; a path under a regular file;
a parent that cannot be made or written; a name (or its temporary, ``atomic.temporary_name``) longer than the
file system allows; a path that is, lies inside or holds one of the run's inputs; an existing path unless
``overwrite``, and with ``overwrite`` anything but an empty folder or a previous output of the same command
(recognised by its marker file, e.g. a map folder's ``build.json``). Leftover temporaries of a killed earlier
write are dealt with (``atomic.sweep_temporaries``).

``check_outputs`` does the same for output files named by settings (``gsff eval --json``, a dataset pipeline's
``benchmark.md``): none may replace an input, an existing file directly in an input folder, or another output,
and each must be writable as a file (``check_output_file``); those refusals are InvalidConfigError.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from gsff_plugin.errors import InvalidConfigError, OutputExistsError, OutputPathError

from .atomic import sweep_temporaries, temporary_name


def _nearest_existing(path: Path) -> Path:
    """``path`` or its closest ancestor that exists (``lexists``: a link counts)."""
    while not os.path.lexists(path) and path != path.parent:
        path = path.parent
    return path


def _name_max(folder: Path) -> int:
    try:
        return os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        return 255


def _check_names(path: Path, existing: Path, option: str) -> None:
    """Every part of ``path`` below ``existing``, and the temporary of its last part, fit the file system."""
    limit = _name_max(existing if existing.is_dir() else existing.parent)
    new_parts = path.parts[len(existing.parts):] if path != existing else ()
    for name in (*new_parts, temporary_name(path.name)):
        size = len(name.encode("utf-8", "surrogateescape"))
        if size > limit or "\0" in name:
            raise OutputPathError(
                f"{option}: the name {name[:40]!r}... is {size} bytes, longer than the {limit} bytes the file "
                f"system allows (in {existing}); choose a shorter {option}"
            )


def _check_writable(folder: Path, path: Path, option: str) -> None:
    """Create and remove a probe folder in ``folder`` (the only reliable test, root and ACLs included)."""
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".gsff-probe-", dir=folder))
    except OSError as error:
        raise OutputPathError(
            f"{option} {path}: cannot create anything in {folder} ({error.strerror}); choose a writable "
            f"{option} or fix the folder's permissions"
        ) from None


def _check_inputs(path: Path, inputs: Iterable[tuple[str, str | Path]], option: str) -> None:
    """OutputPathError when ``path`` (resolved: links followed) is, lies inside or holds one of ``inputs``."""
    resolved = path.resolve()
    for label, value in inputs:
        if value is None:
            continue
        source = Path(value).resolve()
        if resolved == source:
            relation = "is"
        elif source in resolved.parents:
            relation = "lies inside"
        elif resolved in source.parents:
            relation = "holds"
        else:
            continue
        raise OutputPathError(
            f"{option} {path} {relation} the {label} {value}; an output never replaces or mixes with an "
            f"input: choose an {option} outside the inputs"
        )


def check_output(
    path: str | Path,
    overwrite: bool = False,
    marker: str = "build.json",
    inputs: Iterable[tuple[str, str | Path | None]] = (),
    option: str = "--out",
    kind: str = "output folder",
) -> Path:
    """Check that ``path`` can be written (see the module docstring); returns it as a Path.

    ``marker``: the file a previous output of this kind holds (only such a folder, or an empty one, is
    replaced with ``overwrite``); ``inputs``: ``(label, path)`` pairs the output must keep away from;
    ``option`` / ``kind``: how messages name the setting and the output. Raises OutputPathError /
    OutputExistsError.
    """
    path = Path(path)
    absolute = Path(os.path.abspath(path))
    existing = _nearest_existing(absolute)
    _check_names(absolute, existing, option)
    if path.is_symlink() and not path.exists():
        raise OutputPathError(
            f"{option} {path} is a symbolic link to {os.readlink(path)}, which does not exist; remove the "
            f"link or choose another {option}"
        )
    if existing != absolute and not existing.is_dir():
        raise OutputPathError(
            f"{option} {path}: {existing} is a file, not a folder, so nothing can be created under it; "
            f"choose another {option}"
        )
    _check_inputs(path, inputs, option)
    if path.exists():
        if not overwrite:
            raise OutputExistsError(
                f"{path} already exists; choose another {option} or pass --overwrite to replace a previous "
                f"{kind}"
            )
        if not path.is_dir():
            raise OutputExistsError(
                f"{option} {path} is a file, not a {kind}; --overwrite only replaces a previous {kind}: "
                f"choose another {option}"
            )
        if any(path.iterdir()) and not (path / marker).is_file():
            raise OutputExistsError(
                f"{option} {path} is a folder but not a {kind} (no {marker}); --overwrite only replaces a "
                f"previous {kind}: choose another {option}"
            )
    _check_writable(existing if existing != absolute else absolute.parent, path, option)
    sweep_temporaries(absolute)
    return path


def same_file(a: Path, b: Path) -> bool:
    """True when ``a`` and ``b`` are one file: the same path once links and ``..`` are resolved, or (both existing)
    the same file by identity (a hard link to an input is that input)."""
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
            if same_file(out, other):
                raise InvalidConfigError(f"{what} {out} is also {other_what}; give the outputs different names")
        for in_what, source in inputs:
            inside = source.is_dir() and out.exists() and out.resolve().parent == source.resolve()
            if inside or same_file(out, source):
                raise InvalidConfigError(
                    f"{what} {out} would overwrite the input {in_what} {source}; write the output elsewhere"
                )
        check_output_file(what, out)
        named.append((what, out))
