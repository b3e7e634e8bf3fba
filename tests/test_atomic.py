"""Atomic file and folder writes: the target appears whole or not at all, and no temporary is left."""

from __future__ import annotations

import pytest
from gsff_plugin.adapters.atomic import atomic_folder, atomic_path, atomic_write_text

from gsff_plugin.errors import OutputExistsError


class Boom(Exception):
    pass


def test_write_text_creates_parents_and_replaces(tmp_path):
    target = tmp_path / "a" / "b" / "out.txt"
    atomic_write_text(target, "first\n")
    atomic_write_text(target, "second é\n")
    assert target.read_text(encoding="utf-8") == "second é\n"
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.txt"]


@pytest.mark.parametrize("error", [Boom, KeyboardInterrupt])
def test_failed_file_write_keeps_old_file_and_no_temporary(tmp_path, error):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(error), atomic_path(target) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".out.txt.")
        tmp.write_text("half")
        raise error
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_folder_write_renames_into_place(tmp_path):
    target = tmp_path / "map"
    with atomic_folder(target) as tmp:
        assert tmp.is_dir() and not any(tmp.iterdir()) and not target.exists()
        (tmp / "x.txt").write_text("1")
        (tmp / "sub").mkdir()
        (tmp / "sub" / "y.txt").write_text("2")
    assert (target / "x.txt").read_text() == "1" and (target / "sub" / "y.txt").read_text() == "2"
    assert [p.name for p in tmp_path.iterdir()] == ["map"]


def test_existing_folder_is_an_error_before_any_work(tmp_path):
    target = tmp_path / "map"
    target.mkdir()
    (target / "keep").write_text("k")
    entered = False
    with pytest.raises(OutputExistsError, match="already exists"):
        with atomic_folder(target):
            entered = True
    assert not entered
    assert (target / "keep").read_text() == "k"
    assert [p.name for p in tmp_path.iterdir()] == ["map"]


def test_folder_appearing_during_the_write_is_not_replaced(tmp_path):
    target = tmp_path / "map"
    with pytest.raises(OutputExistsError, match="appeared"):
        with atomic_folder(target) as tmp:
            (tmp / "new").write_text("n")
            target.mkdir()
            (target / "other").write_text("o")
    assert [p.name for p in target.iterdir()] == ["other"]
    assert [p.name for p in tmp_path.iterdir()] == ["map"]


def test_overwrite_replaces_the_whole_folder(tmp_path):
    target = tmp_path / "map"
    target.mkdir()
    (target / "stale").write_text("s")
    with atomic_folder(target, overwrite=True) as tmp:
        (tmp / "fresh").write_text("f")
    assert [p.name for p in target.iterdir()] == ["fresh"]
    assert [p.name for p in tmp_path.iterdir()] == ["map"]


@pytest.mark.parametrize("error", [Boom, KeyboardInterrupt])
@pytest.mark.parametrize("overwrite", [False, True])
def test_failed_folder_write_leaves_nothing_behind(tmp_path, error, overwrite):
    target = tmp_path / "map"
    if overwrite:
        target.mkdir()
        (target / "old").write_text("o")
    with pytest.raises(error), atomic_folder(target, overwrite=overwrite) as tmp:
        (tmp / "half").write_text("h")
        raise error
    if overwrite:
        assert [p.name for p in target.iterdir()] == ["old"]
    else:
        assert not target.exists()
    assert [p.name for p in tmp_path.iterdir()] == (["map"] if overwrite else [])
