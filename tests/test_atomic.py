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
    from gsff_plugin.adapters.atomic import OWNER_FILE

    target = tmp_path / "map"
    with atomic_folder(target) as tmp:
        assert tmp.is_dir() and [p.name for p in tmp.iterdir()] == [OWNER_FILE] and not target.exists()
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


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_a_legal_245_character_name_has_a_legal_temporary(tmp_path, kind):
    target = tmp_path / ("m" * 245)
    if kind == "file":
        atomic_write_text(target, "x")
        assert target.read_text() == "x"
    else:
        with atomic_folder(target) as tmp:
            assert len(tmp.name.encode()) <= 255
            (tmp / "x").write_text("1")
        assert (target / "x").read_text() == "1"
    assert [p.name for p in tmp_path.iterdir()] == [target.name]


def _dead_pid() -> int:
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_temporaries_of_a_killed_write_are_removed_or_reported(tmp_path, caplog):
    import json
    import socket

    from gsff_plugin.adapters.atomic import OWNER_FILE

    from gsff_plugin import logger

    target = tmp_path / "map"
    stale = tmp_path / ".map.0123456789ab.tmp"  # a folder of a killed process of this host: removed
    stale.mkdir()
    (stale / "half.h5").write_text("h")
    (stale / OWNER_FILE).write_text(json.dumps({"host": socket.gethostname(), "pid": _dead_pid()}))
    foreign = tmp_path / ".map.ba9876543210.tmp"  # no owner file (a file temporary): reported, kept
    foreign.write_text("f")
    unrelated = tmp_path / ".other.0123456789ab.tmp"
    unrelated.mkdir()
    logger.addHandler(caplog.handler)
    try:
        with atomic_folder(target) as tmp:
            (tmp / "x").write_text("1")
    finally:
        logger.removeHandler(caplog.handler)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["map", foreign.name, unrelated.name])
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warnings) == 1 and str(foreign) in warnings[0] and "delete" in warnings[0]


def test_a_temporary_of_a_running_process_is_left_alone(tmp_path):
    import json
    import os
    import socket

    from gsff_plugin.adapters.atomic import OWNER_FILE

    running = tmp_path / ".map.0123456789ab.tmp"
    running.mkdir()
    (running / OWNER_FILE).write_text(json.dumps({"host": socket.gethostname(), "pid": os.getpid()}))
    with atomic_folder(tmp_path / "map") as tmp:
        (tmp / "x").write_text("1")
    assert running.is_dir() and (tmp_path / "map" / "x").is_file()
    assert not (tmp_path / "map" / OWNER_FILE).exists()


def test_a_folder_never_replaces_a_file(tmp_path):
    target = tmp_path / "map"
    target.write_text("user data")
    entered = False
    with pytest.raises(OutputExistsError, match="is a file"):
        with atomic_folder(target, overwrite=True):
            entered = True
    assert not entered and target.read_text() == "user data"


def test_a_scratch_folder_removes_those_of_killed_runs_and_itself(tmp_path, monkeypatch, caplog):
    import json
    import os
    import socket
    import tempfile

    from gsff_plugin.adapters.atomic import OWNER_FILE, scratch_folder

    from gsff_plugin import logger

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # TMPDIR for this test
    host = socket.gethostname()
    killed = tmp_path / "gsff-windows-killed"  # a run killed with its 3 MB of windows: removed and said
    killed.mkdir()
    (killed / "chunk-1.bin").write_bytes(b"\0" * 3 * 2**20)
    (killed / OWNER_FILE).write_text(json.dumps({"host": host, "pid": _dead_pid()}))
    running = tmp_path / "gsff-windows-running"  # another build of this host still at work: kept
    running.mkdir()
    (running / OWNER_FILE).write_text(json.dumps({"host": host, "pid": os.getppid()}))
    unowned = tmp_path / "gsff-windows-unowned"  # no owner file (not ours to judge): kept
    unowned.mkdir()
    other = tmp_path / "other-killed"  # another prefix: kept
    other.mkdir()
    (other / OWNER_FILE).write_text(json.dumps({"host": host, "pid": _dead_pid()}))
    logger.addHandler(caplog.handler)
    try:
        with pytest.raises(KeyboardInterrupt), scratch_folder("gsff-windows-") as folder:
            assert folder.parent == tmp_path and folder.name.startswith("gsff-windows-")
            assert json.loads((folder / OWNER_FILE).read_text()) == {"host": host, "pid": os.getpid()}
            (folder / "chunk-1.bin").write_bytes(b"1")
            raise KeyboardInterrupt  # Ctrl-C, or SIGTERM through gsff's handler
    finally:
        logger.removeHandler(caplog.handler)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gsff-windows-running", "gsff-windows-unowned",
                                                          "other-killed"]
    (message,) = [r.getMessage() for r in caplog.records if "removed" in r.getMessage()]
    assert message == f"removed {killed} (3.0 MB), left by a process that ended without removing it"
