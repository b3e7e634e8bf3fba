"""benchmarks/device_check.sh in its CPU mode (the CPU half), and the driver's failure reporting, each run as a
process and judged by what it printed.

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
BEGIN, END = "<!-- device-check:begin -->", "<!-- device-check:end -->"
PAPER_A1_STAGES = {"split", "pre_filter", "aggregation", "sampling", "registration"}
"""The build stages of the paper's Table A1, which the build part times."""


def check_env(tmp: Path) -> dict:
    env = {**os.environ, "GSFF_DEVICE_CHECK_PYTHON": sys.executable, "GSFF_DEVICE_CHECK_SKIP_INSTALL": "1",
           "GSFF_DEVICE_CHECK_CPU": "1", "GSFF_DEVICE_CHECK_LOGS": str(tmp / "logs")}
    env.pop("GSFF_DEVICE_CHECK_START", None)
    return env


@pytest.fixture(scope="module")
def cpu_run(tmp_path_factory):
    """(completed process, the docs copy it wrote) of ``device_check.sh --write-docs --docs COPY``."""
    tmp = tmp_path_factory.mktemp("device_check")
    docs = tmp / "GPU.md"
    shutil.copy(ROOT / "docs" / "GPU.md", docs)
    run = subprocess.run(["bash", str(ROOT / "benchmarks" / "device_check.sh"), "--write-docs", "--docs", str(docs)],
                         env=check_env(tmp), capture_output=True, text=True, timeout=300)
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
    assert PAPER_A1_STAGES <= set(stages)
    localized = by_measure[("localize", "queries localized, median error")]
    assert re.match(r"[12] / 2, ", localized)
    assert any(m.startswith("random map of 10,000 points") for p, m in by_measure)
    assert re.fullmatch(r"\d+ s", by_measure[("total", "elapsed (install included)")])


def test_write_docs_puts_the_table_between_the_markers(cpu_run):
    run, docs = cpu_run
    text = docs.read_text()
    before, inside = text.split(BEGIN)[0], text.split(BEGIN)[1].split(END)[0]
    original = (ROOT / "docs" / "GPU.md").read_text()
    assert before == original.split(BEGIN)[0]
    assert text.split(END)[1] == original.split(END)[1]
    assert "(CPU half only)" in inside and table_rows(inside) == table_rows(run.stdout)


def test_parts_out_of_the_budget_are_fail_rows_and_the_exit_status_is_1(tmp_path):
    """A budget too small for any part: every part is a "not run" FAIL row, the total too, exit status 1."""
    run = subprocess.run([sys.executable, "-m", "benchmarks.device_check", "--budget-s", "1"], cwd=ROOT,
                         env=check_env(tmp_path), capture_output=True, text=True, timeout=120)
    assert run.returncode == 1, run.stdout[-3000:] + run.stderr[-3000:]
    rows = table_rows(run.stdout)
    not_run = [r[0] for r in rows if r[1] == "not run"]
    assert not_run == ["raster", "build", "localize"]
    assert all(r[2] == "out of the time budget" and r[-1] == "FAIL" for r in rows if r[1] == "not run")
    assert rows[-1][0] == "total" and rows[-1][-1] == "FAIL"
