"""benchmarks/device_check.sh in its CPU mode (the CPU half), and the driver's failure and summary reporting.

The script runs as CI runs it: the current interpreter (GSFF_DEVICE_CHECK_PYTHON, no install), the CPU half
forced (GSFF_DEVICE_CHECK_CPU=1) so that a machine with a GPU runs the same quick check, the table written into
a copy of docs/GPU.md.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import device_check  # noqa: E402


@pytest.fixture(scope="module")
def cpu_run(tmp_path_factory):
    """(completed process, the docs copy it wrote) of ``device_check.sh --write-docs --docs COPY``."""
    tmp = tmp_path_factory.mktemp("device_check")
    docs = tmp / "GPU.md"
    shutil.copy(ROOT / "docs" / "GPU.md", docs)
    env = {**os.environ, "GSFF_DEVICE_CHECK_PYTHON": sys.executable, "GSFF_DEVICE_CHECK_SKIP_INSTALL": "1",
           "GSFF_DEVICE_CHECK_CPU": "1", "GSFF_DEVICE_CHECK_LOGS": str(tmp / "logs")}
    env.pop("GSFF_DEVICE_CHECK_START", None)
    run = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_check.sh"), "--write-docs", "--docs", str(docs)],
                         env=env, capture_output=True, text=True, timeout=300)
    return run, docs


def table_rows(text: str) -> list[list[str]]:
    return [[cell.strip() for cell in line.strip().strip("|").split("|")] for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| part ")]


def test_cpu_mode_runs_every_part_and_reports_it(cpu_run):
    run, _ = cpu_run
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "no CUDA GPU found" in run.stdout
    rows = table_rows(run.stdout)
    assert all(r[-1] == "ok" for r in rows), [r for r in rows if r[-1] != "ok"]
    by_measure = {(r[0], r[1]): r[2] for r in rows}
    assert by_measure[("install", "Python environment")].startswith("given interpreter")
    for part in ("raster", "build", "localize"):
        assert re.fullmatch(r"\d+\.\d s", by_measure[(part, "part time")])
    # The benchmarks' numbers, each parsed from what its code path printed.
    per_view = next(v for (p, m), v in by_measure.items() if p == "raster" and m.startswith("torch,"))
    assert re.fullmatch(r"\d+\.\d ms, peak \d+ MiB, [\d,]+ hits", per_view) and not per_view.endswith(" 0 hits")
    stages = {m.removeprefix("stage "): v for (p, m), v in by_measure.items() if m.startswith("stage ")}
    assert set(device_check.PAPER_A1) <= set(stages)
    localized = by_measure[("localize", "queries localized, median error")]
    assert re.match(r"[12] / 2, ", localized)
    assert any(m.startswith("random map of 10,000 points") for p, m in by_measure)
    assert re.fullmatch(r"\d+ s", by_measure[("total", "elapsed (install included)")])


def test_write_docs_puts_the_table_between_the_markers(cpu_run):
    run, docs = cpu_run
    text = docs.read_text()
    before, inside = text.split(device_check.BEGIN)[0], text.split(device_check.BEGIN)[1].split(device_check.END)[0]
    original = (ROOT / "docs" / "GPU.md").read_text()
    assert before == original.split(device_check.BEGIN)[0]
    assert text.split(device_check.END)[1] == original.split(device_check.END)[1]
    assert "(CPU half only)" in inside and table_rows(inside) == table_rows(run.stdout)


def test_a_failing_or_hanging_part_is_a_fail_row_and_the_rest_still_runs(tmp_path):
    row = device_check.ROW + '{"part": "p", "measure": "m", "measured": "1 s", "target": "", "paper": "", ' \
                             '"status": "ok"}'
    failing = device_check.Part("p", [sys.executable, "-c", f"print({row!r}); raise SystemExit(3)"], 10, 1)
    rows = device_check.run_part(failing, 30, tmp_path)
    assert [r["measure"] for r in rows] == ["m", "error", "part time"]
    assert "exit status 3" in rows[1]["measured"] and rows[1]["status"] == "FAIL" and rows[2]["status"] == "FAIL"
    hanging = device_check.Part("q", [sys.executable, "-c", "import time; time.sleep(30)"], 10, 1)
    rows = device_check.run_part(hanging, 1, tmp_path)
    assert "timed out after 1 s" in rows[0]["measured"] and rows[-1]["status"] == "FAIL"
    assert (tmp_path / "q.log").is_file()


def test_pytest_summary_and_failures_become_rows():
    stdout = "..F.s\nFAILED tests/test_gpu_raster.py::test_x[gpu] - AssertionError: 3 != 4\n" \
             "===== 1 failed, 3 passed, 1 skipped in 12.30s =====\n"
    rows = device_check.pytest_rows(stdout, 1)
    assert rows[0]["measured"] == "1 failed, 3 passed, 1 skipped in 12.30s" and rows[0]["status"] == "FAIL"
    assert rows[1]["measured"] == "tests/test_gpu_raster.py::test_x[gpu]"
    assert device_check.pytest_rows("3 passed in 1.00s\n", 0)[0]["status"] == "ok"
    assert device_check.pytest_rows("12 skipped, 9 deselected in 9.47s\n", 0)[0]["status"] == "FAIL"  # none ran
