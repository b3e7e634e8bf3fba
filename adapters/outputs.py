"""Checks of output paths before any work: a build, a localization, a demo, a dataset run or a synthetic scene
fails in seconds, not after.

``check_outputs_apart`` is the one check that an output is not an input: no output is, holds or replaces an input
(a file of an input folder), an output folder written whole does not lie inside an input folder, and no two
outputs are one file; its refusals are OutputPathError naming both settings and the fix.

``check_output`` checks an output folder (a map, a demo, a synthetic scene): besides ``check_outputs_apart`` it
refuses a dangling symbolic link; a path under a regular file; a parent that cannot be made or written; a name (or
its temporary, ``atomic.temporary_name``) longer than the file system allows; an existing path unless
``overwrite``, and with ``overwrite`` anything but an empty folder or a previous output of the same command
(recognised by its marker file, e.g. a map folder's ``build.json``). Leftover temporaries of a killed earlier
write are dealt with (``atomic.sweep_temporaries``).

``check_output_files`` does the same for output files (``gsff localize --out`` and its statistics, ``gsff eval
--json``, a dataset pipeline's ``benchmark.md``): ``check_outputs_apart``, then each must be writable as a file
(``check_output_file``, InvalidConfigError).
"""

from __future__ import annotations

import os
import shutil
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


ROOM_MARGIN_MB = 16
"""Room kept beside an output's estimated size (``check_room``), for the file system's own blocks."""


def check_room(path: str | Path, needed_bytes: int, what: str) -> None:
    """OutputPathError when the disk that ``path`` will be written on has less free room than ``needed_bytes``
    plus a tenth and ``ROOM_MARGIN_MB``; ``what`` names the output in the message."""
    folder = _nearest_existing(Path(path).absolute().parent)
    free = shutil.disk_usage(folder).free
    wanted = 1.1 * needed_bytes + ROOM_MARGIN_MB * 2**20
    if free < wanted:
        raise OutputPathError(
            f"{path}: the {what} will take about {needed_bytes / 2**20:.0f} MB, and the disk of {folder} has "
            f"{free / 2**20:.0f} MB free; make room there or choose another place"
        )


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


def _resolved(path: Path) -> Path:
    """``path`` absolute with its links and ``..`` resolved as far as they go (a symlink loop stays as it is,
    where ``Path.resolve`` raises RuntimeError)."""
    return Path(os.path.realpath(path))


def _relation(output: Path, source: Path, folder: bool) -> str | None:
    """How ``output`` (resolved) stands to the input ``source`` (resolved), in words, when that is a refusal:
    "is" (also the same file by identity: a hard link), "holds", "would replace a file of" (an existing path
    under an input folder) or, for an output ``folder`` written whole, "lies inside"; else None."""
    if output == source or (output.exists() and source.exists() and os.path.samefile(output, source)):
        return "is"
    if output in source.parents:
        return "holds"
    if source in output.parents:
        if folder:
            return "lies inside"
        if os.path.lexists(output):
            return "would replace a file of"
    return None


def check_outputs_apart(
    outputs: Iterable[tuple[str, str | Path]],
    inputs: Iterable[tuple[str, str | Path | None]],
    folders: bool = False,
) -> None:
    """OutputPathError when an output would replace or mix with an input (see the module docstring).

    ``outputs`` and ``inputs`` are ``(setting, path)`` pairs, e.g. ``("--out", path)`` and ``("3DGS file
    (--gaussians)", path)``; inputs that are None are skipped. Paths are compared resolved (links and ``..``
    followed). ``folders``: the outputs are folders written whole (a map folder), which may not lie inside an input
    folder either; output files may, unless they would replace a file there.
    """
    inputs = [(label, Path(value), _resolved(Path(value))) for label, value in inputs if value is not None]
    named: list[tuple[str, Path, Path]] = []
    for option, out in outputs:
        out = Path(out)
        resolved = _resolved(out)
        for other_option, other, other_resolved in named:
            if _relation(resolved, other_resolved, folders) == "is":
                raise OutputPathError(f"{option} {out} is also {other_option} {other}; give the outputs different "
                                      "names")
        for label, value, source in inputs:
            relation = _relation(resolved, source, folders)
            if relation is not None:
                raise OutputPathError(
                    f"{option} {out} {relation} the {label} {value}; an output never replaces or mixes with an "
                    f"input: choose an {option} outside the inputs"
                )
        named.append((option, out, resolved))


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
    check_outputs_apart([(option, path)], inputs, folders=True)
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


def check_output_files(
    outputs: Iterable[tuple[str, str | Path]], inputs: Iterable[tuple[str, str | Path | None]]
) -> None:
    """Refuse output files that would replace an input or each other (``check_outputs_apart``: OutputPathError),
    or cannot be written (``check_output_file``: InvalidConfigError). ``outputs`` and ``inputs`` are
    ``(setting, path)`` pairs, e.g. ``("--json", path)``."""
    outputs = [(option, Path(out)) for option, out in outputs]
    check_outputs_apart(outputs, inputs)
    for option, out in outputs:
        check_output_file(option, out)
