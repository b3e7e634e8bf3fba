"""``gsff`` ends every user mistake in one line and exit code 2, Ctrl-C in one line and 130, SIGTERM in one line
and 143; bugs keep a traceback.

End to end through the installed ``gsff`` command in a subprocess, and through ``main`` with a subcommand that
raises.
"""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from gsff_plugin import logger
from gsff_plugin.cli import eval as eval_command
from gsff_plugin.cli import main
from gsff_plugin.errors import InputFileError

GSFF = str(Path(sys.executable).with_name("gsff"))
SIGINT_AFTER_S = 1.0
"""Seconds between the first log line of the subcommand (its work has begun) and the SIGINT."""


def gsff(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([GSFF, *args], cwd=cwd, capture_output=True, text=True, timeout=300)


def error_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if "gsff ERROR]" in line]


def test_user_mistakes_end_in_one_line_and_exit_code_2(tmp_path):
    (tmp_path / "results.bin").write_bytes(bytes(range(128, 256)) * 8)
    (tmp_path / "gt_test.txt").write_text("a.png 1 0 0 0 0 0 0 525\n")
    (tmp_path / "results.txt").write_text("a.png 1 0 0 0 0 0 0\n")  # fine, but --json is a folder
    (tmp_path / "folder").mkdir()
    cases = [
        (["--results", "results.bin"], "results.bin: not a text file"),
        (["--results", "results.txt", "--json", "folder"], "--json folder: is a folder"),
    ]
    for args, message in cases:
        done = gsff("eval", "--gt", "gt_test.txt", *args, cwd=tmp_path)
        assert done.returncode == 2, done.stderr
        assert len(done.stderr.splitlines()) == 1 and message in done.stderr, done.stderr


def raising(error: BaseException):
    def run(args) -> int:
        raise error

    return run


@pytest.mark.parametrize(
    ("error", "code", "message"),
    [
        (InputFileError("x.txt: bad line; fix it"), 2, "x.txt: bad line; fix it"),
        (PermissionError(13, "Permission denied", "out/report.json"), 2, "Permission denied: 'out/report.json'"),
        (KeyboardInterrupt(), 130, "interrupted"),
        # a full disk, with or without the path (h5py's error names none): one line, not a traceback
        (OSError(28, "No space left on device"), 2, "the disk is full (No space left on device): make room"),
        (OSError(28, "No space left on device", "out/report.json"), 2,
         "the disk is full writing out/report.json (No space left on device)"),
    ],
)
def test_main_turns_user_errors_and_ctrl_c_into_one_line(monkeypatch, caplog, error, code, message):
    monkeypatch.setattr(logger, "propagate", True)
    monkeypatch.setattr(eval_command, "run", raising(error))
    assert main(["eval", "--results", "r.txt", "--gt", "g.txt"]) == code
    errors = {record.getMessage() for record in caplog.records if record.levelname == "ERROR"}
    assert len(errors) == 1 and message in errors.pop()
    with pytest.raises(type(error)):  # --debug shows the traceback
        main(["--debug", "eval", "--results", "r.txt", "--gt", "g.txt"])


@pytest.mark.parametrize("error", [ValueError("a bug"), OSError("no path named"), RuntimeError("a bug")])
def test_bugs_keep_their_traceback(monkeypatch, error):
    monkeypatch.setattr(eval_command, "run", raising(error))
    with pytest.raises(type(error)):
        main(["eval", "--results", "r.txt", "--gt", "g.txt"])


def interrupt(args: list[str], cwd: Path) -> tuple[int, str]:
    """Run ``gsff ARGS``, send SIGINT once its first log line is out (its work has begun); (exit code, stderr)."""
    # SIGINT back to its default in the child: a test run started in the background (nohup, &) ignores SIGINT,
    # its children inherit that, and Python then installs no KeyboardInterrupt handler
    process = subprocess.Popen([GSFF, *args], cwd=cwd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first = ""
    while " gsff " not in first and process.poll() is None:  # a log line of gsff's (after progress bars)
        first += process.stderr.readline()
    assert " gsff " in first and "Warning" not in first, first  # not a Python warning
    time.sleep(SIGINT_AFTER_S)
    assert process.poll() is None, "the command ended before the SIGINT"
    process.send_signal(signal.SIGINT)
    rest = process.stderr.read()
    return process.wait(timeout=120), first + rest


def assert_interrupted(code: int, stderr: str, folder: Path, before: set[str]) -> None:
    assert code == 130, stderr
    assert "Traceback" not in stderr and error_lines(stderr)[-1].endswith("] interrupted"), stderr
    assert len(error_lines(stderr)) == 1, stderr
    assert set(os.listdir(folder)) == before  # no output folder, no hidden temporary


@pytest.mark.slow
def test_ctrl_c_during_synth_prints_one_line_exits_130_and_leaves_nothing(tmp_path):
    code, stderr = interrupt(["synth", "--out", "scene", "--preset", "tiny"], tmp_path)
    assert_interrupted(code, stderr, tmp_path, set())


@pytest.mark.slow
def test_ctrl_c_during_build_prints_one_line_exits_130_and_leaves_nothing(tmp_path):
    from gsff_plugin.adapters.synthetic_io import write_scene

    from gsff_plugin.synthetic import make_scene

    write_scene(make_scene("tiny", 0, num_train=4, num_query=1), tmp_path / "scene")
    args = ["build", "--colmap", "scene/sparse", "--images", "scene/images", "--gaussians", "scene/gaussians.ply",
            "--out", "map", "--device", "cpu"]  # fmt: skip
    code, stderr = interrupt(args, tmp_path)
    assert_interrupted(code, stderr, tmp_path, {"scene"})


@pytest.mark.slow
def test_sigterm_during_the_point_refinement_unwinds_like_ctrl_c_and_removes_the_window_files(tmp_path):
    # what kill, timeout, Slurm and docker stop send: one line, exit 143, no native stack dump (pycolmap's failure
    # handler), no output folder, and the temporary window folder of the point refinement removed
    from gsff_plugin.adapters.synthetic_io import write_scene

    from gsff_plugin.synthetic import make_scene

    write_scene(make_scene("tiny", 0, num_train=4, num_query=1), tmp_path / "scene")
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    args = ["build", "--colmap", "scene/sparse", "--images", "scene/images", "--gaussians", "scene/gaussians.ply",
            "--out", "map", "--device", "cpu", "--refine-points-memory-mb", "1"]  # fmt: skip
    process = subprocess.Popen([GSFF, *args], cwd=tmp_path, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                               text=True, env={**os.environ, "TMPDIR": str(scratch)})
    stderr = []
    reader = threading.Thread(target=lambda: stderr.extend(iter(lambda: process.stderr.read(1), "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + 240
    while not any(name.startswith("gsff-windows-") for name in os.listdir(scratch)):  # the windows' folder is made
        assert process.poll() is None and time.monotonic() < deadline, "".join(stderr)
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    code = process.wait(timeout=120)
    reader.join(timeout=10)
    text = "".join(stderr)
    assert code == 143, text
    assert "SIGTERM (@" not in text and "Traceback" not in text and "stack trace" not in text, text
    assert len(error_lines(text)) == 1 and error_lines(text)[0].endswith("] terminated (SIGTERM)"), text
    assert set(os.listdir(tmp_path)) == {"scene", "tmp"} and os.listdir(scratch) == []


@pytest.fixture
def full_disk(tmp_path):
    """A folder on a 64 kB tmpfs filled to the last byte (needs root: skipped where mount is refused)."""
    folder = tmp_path / "full"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(folder)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        with open(folder / "filler", "wb", buffering=0) as filler, pytest.raises(OSError, match="No space left"):
            while True:
                filler.write(b"\0" * 512)
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


def test_a_full_disk_is_one_line_and_leaves_nothing_half_written(tmp_path, full_disk):
    # before: the table printed, then a traceback (OSError: [Errno 28] in write_json)
    (tmp_path / "gt_test.txt").write_text("a.png 1 0 0 0 0 0 0 525\n")
    (tmp_path / "results.txt").write_text("a.png 1 0 0 0 0 0 0\n")
    assert gsff("eval", "--results", "results.txt", "--gt", "gt_test.txt", cwd=tmp_path).returncode == 0
    done = gsff("eval", "--results", "results.txt", "--gt", "gt_test.txt", "--json", str(full_disk / "report.json"),
                cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and len(error_lines(done.stderr)) == 1, done.stderr
    assert "the disk is full" in error_lines(done.stderr)[0] and "No space left on device" in done.stderr
    assert os.listdir(full_disk) == ["filler"]  # no report, no temporary beside it
