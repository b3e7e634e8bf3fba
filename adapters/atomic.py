"""Atomic outputs: write under a temporary name in the target's folder, then rename into place.

A reader never sees a half-written file or folder, and an exception (``KeyboardInterrupt`` included) leaves
nothing behind: the temporary is removed and an existing target is untouched. Temporaries are hidden names
``.<name>.<random>.tmp`` beside the target (only a killed process can leave one).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path

from ..errors import OutputExistsError


def _temporary_beside(path: Path, kind: str = "tmp") -> Path:
    return path.with_name(f".{path.name}.{uuid.uuid4().hex[:12]}.{kind}")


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
    """Yield a fresh empty folder beside ``path``; on success rename it to ``path``.

    An existing ``path`` raises ``OutputExistsError`` (before any work and again at the end) unless
    ``overwrite``; with ``overwrite`` the old one is moved aside, the new one renamed in, then the old one
    deleted (if the rename fails the old one is put back). On an exception the temporary folder is removed.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} already exists; choose another output or pass overwrite=True")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary_beside(path)
    tmp.mkdir()
    try:
        yield tmp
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
