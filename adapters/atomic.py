"""Atomic outputs: write under a temporary name in the target's folder, then rename into place.

A reader never sees a half-written file or folder, and an exception (``KeyboardInterrupt`` included) leaves
nothing behind: the temporary is removed and an existing target is untouched. Temporaries are hidden names
``.<name>.<random>.tmp`` beside the target (only a killed process can leave one); a name longer than
``TEMPORARY_STEM_MAX`` bytes is cut and hashed there, so that any legal final name (255 bytes) has a legal
temporary. A temporary folder holds an owner file (``OWNER_FILE``: host and process id) until it is renamed;
``sweep_temporaries`` removes the ones whose owner process has died on this host and reports the others.
``scratch_folder`` is a working folder in ``TMPDIR`` with the same owner file, so that a later run removes the
folders of killed runs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import socket
import tempfile
import uuid
from collections.abc import Iterator
from glob import escape as glob_escape
from pathlib import Path

from .. import logger
from ..errors import OutputExistsError

TEMPORARY_STEM_MAX = 200
"""Most bytes of the target's name kept in a temporary's name (which adds 18: ``.`` + ``.<12 hex>.tmp``)."""
OWNER_FILE = ".gsff-owner.json"
"""In a temporary folder while it is written: ``{"host": ..., "pid": ...}`` of the writing process."""


_REPORTED: set[Path] = set()
"""Leftover temporaries already reported by this process."""


def _stem(name: str) -> str:
    """``name``, or its first bytes plus ``~`` and 8 hex digits of its SHA-256 when longer than the cap."""
    encoded = name.encode("utf-8", "surrogateescape")
    if len(encoded) <= TEMPORARY_STEM_MAX:
        return name
    head = encoded[: TEMPORARY_STEM_MAX - 9].decode("utf-8", "ignore")
    return f"{head}~{hashlib.sha256(encoded).hexdigest()[:8]}"


def temporary_name(name: str, kind: str = "tmp") -> str:
    """A fresh hidden temporary name for the target name ``name`` (at most TEMPORARY_STEM_MAX + 18 bytes)."""
    return f".{_stem(name)}.{uuid.uuid4().hex[:12]}.{kind}"


def _temporary_beside(path: Path, kind: str = "tmp") -> Path:
    return path.with_name(temporary_name(path.name, kind))


def _owner_alive(folder: Path) -> bool | None:
    """True / False when ``folder``'s owner file names a live / dead process of this host, else None."""
    try:
        owner = json.loads((folder / OWNER_FILE).read_text(encoding="utf-8"))
        pid, host = int(owner["pid"]), str(owner["host"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if host != socket.gethostname():
        return None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def sweep_temporaries(path: str | Path) -> list[Path]:
    """Deal with the temporaries an earlier, killed write of ``path`` left beside it (before new work).

    A temporary folder whose owner process has died on this host is removed (logged); any other leftover
    (a file, a moved-aside ``.old`` folder, a folder of another host) is reported (once per process), with its
    path, for the user to delete. A temporary of a process that still runs is left alone. Returns the paths
    left.
    """
    path = Path(path)
    pattern = re.compile(rf"\.{re.escape(_stem(path.name))}\.[0-9a-f]{{12}}\.(tmp|old)")
    try:
        candidates = [p for p in path.parent.iterdir() if pattern.fullmatch(p.name)]
    except OSError:
        return []
    left = []
    for candidate in sorted(candidates):
        alive = _owner_alive(candidate) if candidate.is_dir() and not candidate.is_symlink() else None
        if alive is False:
            _remove(candidate)
            logger.info("removed %s, left by an earlier write of %s that was killed", candidate, path)
        elif alive is None:
            left.append(candidate)
    new = [p for p in left if p not in _REPORTED]
    _REPORTED.update(new)
    if new:
        logger.warning(
            "%d temporaries of an earlier, interrupted write of %s are left beside it: %s; delete them "
            "if no other process is writing %s", len(new), path, ", ".join(str(p) for p in new), path.name,
        )
    return left


@contextlib.contextmanager
def scratch_folder(prefix: str) -> Iterator[Path]:
    """A fresh folder ``TMPDIR/<prefix><random>`` holding ``OWNER_FILE``, removed on exit (an exception, Ctrl-C
    or SIGTERM included). Before it is made, the folders of that prefix whose owner process has died on this host
    (a run that was killed) are removed, each logged with its size. OSError when the folder cannot be made."""
    for folder in sorted(Path(tempfile.gettempdir()).glob(f"{glob_escape(prefix)}*")):
        if folder.is_dir() and not folder.is_symlink() and _owner_alive(folder) is False:
            size = sum(entry.stat().st_size for entry in folder.rglob("*") if entry.is_file())
            _remove(folder)
            logger.info("removed %s (%.1f MB), left by a process that ended without removing it", folder,
                        size / 2**20)
    with tempfile.TemporaryDirectory(prefix=prefix) as name:
        folder = Path(name)
        owner = {"host": socket.gethostname(), "pid": os.getpid()}
        (folder / OWNER_FILE).write_text(json.dumps(owner), encoding="utf-8")
        yield folder


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary file path beside ``path`` (not created); on success rename it onto ``path``.

    The caller writes the file at the yielded path. An existing ``path`` is replaced; the parent folder is
    created if needed. On an exception the temporary is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary_beside(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically, replacing an existing file."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


@contextlib.contextmanager
def atomic_folder(path: str | Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a fresh folder beside ``path`` (holding only ``OWNER_FILE``); on success rename it to ``path``.

    An existing ``path`` raises ``OutputExistsError`` (before any work and again at the end) unless
    ``overwrite``; with ``overwrite`` the old one is moved aside, the new one renamed in, then the old one
    deleted (if the rename fails the old one is put back). A regular file at ``path`` is never replaced.
    On an exception the temporary folder is removed. Leftovers of killed writes: ``sweep_temporaries``.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(
            f"{path} already exists; choose another output or pass --overwrite to replace it"
        )
    if path.exists() and not path.is_dir():
        raise OutputExistsError(f"{path} is a file, not a folder; refusing to replace it with a folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_temporaries(path)
    tmp = _temporary_beside(path)
    tmp.mkdir()
    try:
        owner = {"host": socket.gethostname(), "pid": os.getpid()}
        (tmp / OWNER_FILE).write_text(json.dumps(owner), encoding="utf-8")
        yield tmp
        (tmp / OWNER_FILE).unlink()
        if not (path.exists() or path.is_symlink()):
            os.rename(tmp, path)
        elif not overwrite:
            raise OutputExistsError(f"{path} appeared while it was being written; nothing was replaced")
        else:
            old = _temporary_beside(path, "old")
            os.rename(path, old)
            try:
                os.rename(tmp, path)
            except BaseException:
                os.rename(old, path)
                raise
            _remove(old)
    finally:
        _remove(tmp)
