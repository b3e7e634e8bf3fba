"""The device check: GPU tests and the CUDA benchmarks in one run, one markdown table (docs/GPU.md).

Usage: benchmarks/device_check.sh [--write-docs]  (it picks or installs the Python environment, then runs this)
       python -m benchmarks.device_check [--write-docs] [--docs PATH] [--cpu] [--budget-s 590]

With a CUDA GPU: ``pytest -m gpu``; the rasterizer (torch and Triton backends, 1M and 3M Gaussians, 640x480 and
1024x768); the whole build of ``gsff synth --preset outdoor --num-gaussians 1000000`` with its stage timings beside
the paper's Table A1, then end-to-end localization of its queries; matching + PnP per query on random maps and
feature extraction (``python -m benchmarks.localize``). Without one (or with ``--cpu`` / GSFF_DEVICE_CHECK_CPU=1) it
says so and runs the CPU half: the same code paths at tiny sizes, so that CI keeps them working.

Every part runs in its own process under a time limit taken from the whole run's budget (``--budget-s``,
counted from GSFF_DEVICE_CHECK_START, the shell script's start, in Unix seconds); a part that fails or runs
out of time gets a FAIL row with the end of its output, and the others still run. The table goes to stdout
and, with ``--write-docs`` (or GSFF_DEVICE_CHECK_WRITE_DOCS=1), between the device-check markers of
``--docs``. Each part's full output is kept in a log folder (GSFF_DEVICE_CHECK_LOGS, default a temporary one).
Exit status 0 when every part passed (on a CPU: the CPU half), else 1.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- device-check:begin -->", "<!-- device-check:end -->"
ROW = "ROW "
"""A child part prints each table row as ``ROW {json}`` on stdout."""
PAPER_A1 = {"split": 0.4, "pre_filter": 10.6, "aggregation": 9.8, "sampling": 10.2, "registration": 33.4}
"""The paper's Table A1: seconds per build stage on one RTX 4090 (a Cambridge scene)."""


@dataclass(frozen=True)
class Part:
    """One part of the check: ``name``, the child command, its time limit (``max_s``, and ``min_s`` kept for it
    from the budget while earlier parts run)."""

    name: str
    command: list[str]
    max_s: float
    min_s: float


@dataclass(frozen=True)
class Sizes:
    """What the benchmarks run at: GPU sizes, or tiny ones for the CPU half."""

    raster_sizes: tuple[int, ...]
    resolutions: tuple[str, ...]
    raster_views: int
    scene: dict
    localize_sizes: tuple[int, ...]
    localize_queries: int
    extractors: tuple[str, ...]


GPU_SIZES = Sizes(
    raster_sizes=(1_000_000, 3_000_000), resolutions=("640x480", "1024x768"), raster_views=3,
    scene={"preset": "outdoor", "num_gaussians": 1_000_000},
    localize_sizes=(100_000, 1_000_000), localize_queries=5, extractors=("disk", "aliked-n16"),
)
CPU_SIZES = Sizes(
    raster_sizes=(20_000,), resolutions=("160x120",), raster_views=2,
    scene={"preset": "tiny", "num_gaussians": 4000, "num_train": 4, "num_query": 2, "size": (160, 120)},
    localize_sizes=(10_000,), localize_queries=2, extractors=(),  # DISK runs in the build part's queries
)


def row(part: str, measure: str, measured: str, target: str = "", paper: str = "", status: str = "ok") -> None:
    """Print one table row for the parent (child side)."""
    print(ROW + json.dumps({"part": part, "measure": measure, "measured": measured, "target": target,
                            "paper": paper, "status": status}), flush=True)


def within(value: float, limit: float) -> str:
    return "ok" if value <= limit else "over target"


def target_row(part: str, measure: str, measured: str, value: float, limit: float, target: str, on_gpu: bool,
               paper: str = "") -> None:
    """A row with a GPU target: shown and checked on a GPU only (the CPU half's sizes are not the targets')."""
    if on_gpu:
        row(part, measure, measured, target, paper, within(value, limit))
    else:
        row(part, measure, measured, "(GPU only)", paper)


# ---- child parts: each runs in its own process and prints ROW lines ------------------------------------------


def part_raster(sizes: Sizes, device_name: str) -> None:
    """Seconds and peak memory per view of ``view_max_weights`` on the room scene (``synthetic.room``)."""
    import torch

    from benchmarks.common import time_view
    from gsff_plugin.raster import view_max_weights
    from gsff_plugin.raster.weights import DEFAULT_BUDGET
    from gsff_plugin.synthetic.room import room_view, surface_scene

    device = torch.device(device_name)
    backends = ["torch", "triton"] if device.type == "cuda" else ["torch"]
    for num in sizes.raster_sizes:
        clock = time.perf_counter()
        gaussians = surface_scene(num).to(device)
        row("raster", f"make the {num / 1e6:g}M-Gaussian scene", f"{time.perf_counter() - clock:.1f} s")
        for resolution in sizes.resolutions:
            width, height = (int(v) for v in resolution.split("x"))
            for backend in backends:
                # warm-up (Triton compiles here), then the median over the views
                view_max_weights(gaussians, *room_view(99, width, height), width, height, backend=backend)
                seconds, _, peak, hits = time_view(gaussians, width, height, backend, DEFAULT_BUDGET, 0.1,
                                                   sizes.raster_views, device)
                measure = f"{backend}, {num / 1e6:g}M Gaussians, {resolution}, per view"
                measured = f"{seconds * 1e3:.1f} ms, peak {peak / 2**20:.0f} MiB, {len(hits):,} hits"
                if (backend, num, resolution) == ("triton", 1_000_000, "640x480"):
                    target_row("raster", measure, measured, seconds, 5e-3, "<= 5 ms", True)
                else:
                    row("raster", measure, measured)
        del gaussians


def part_build(sizes: Sizes, device_name: str, work: Path) -> None:
    """Make the synthetic scene, build its map (stage timings beside Table A1), localize its queries."""
    from gsff_plugin.adapters import read_results
    from gsff_plugin.adapters.synthetic_io import write_scene
    from gsff_plugin.eval.metrics import compute_errors, summarize

    from gsff_plugin.config import LocalizerConfig, RunSettings
    from gsff_plugin.pipelines.build import build_map
    from gsff_plugin.pipelines.localize import localize
    from gsff_plugin.synthetic import make_scene

    on_gpu = device_name == "cuda"
    spec = dict(sizes.scene)
    clock = time.perf_counter()
    scene = make_scene(spec.pop("preset"), 0, device=device_name, **spec)
    write_scene(scene, work / "scene")
    name = f"{scene.preset.name}, {len(scene.gaussians):,} Gaussians, {len(scene.train_views)} views"
    row("build", f"synth ({name})", f"{time.perf_counter() - clock:.1f} s")
    del scene

    scene_dir = work / "scene"
    clock = time.perf_counter()
    gsff_map = build_map(scene_dir / "sparse", scene_dir / "images", scene_dir / "gaussians.ply", work / "map",
                         run=RunSettings(device=device_name))
    total = time.perf_counter() - clock
    timings = gsff_map.stats["timings"]
    for stage, seconds in timings.items():
        paper = f"{PAPER_A1[stage]} s" if stage in PAPER_A1 else ""
        row("build", f"stage {stage}", f"{seconds:.1f} s", paper=paper)
    target_row("build", f"whole build ({len(gsff_map):,} map points)", f"{total:.1f} s", total, 30.0, "<= 30 s",
               on_gpu, f"{sum(PAPER_A1.values()):.1f} s")

    # a speed check: the confidence gate is off, so that the CPU half's tiny scene (too few inliers to pass it)
    # still times every stage and scores its poses
    results = localize(work / "map", scene_dir / "queries_with_intrinsics.txt", scene_dir / "images",
                       work / "results.txt", config=LocalizerConfig(confidence_gate=False),
                       run=RunSettings(device=device_name))
    timed = results[1:] if len(results) > 1 else results  # the first query loads the extractor
    for stage in ("extract", "match", "pnp", "refine"):
        row("localize", f"{stage} per query (median)",
            f"{statistics.median(getattr(r, stage + '_ms') for r in timed):.1f} ms")
    end_to_end = statistics.median(r.extract_ms + r.match_ms + r.pnp_ms + r.refine_ms for r in timed)
    target_row("localize", f"end to end per query (median of {len(timed)})", f"{end_to_end:.1f} ms", end_to_end,
               50.0, "<= 50 ms", on_gpu)
    summary = summarize(compute_errors(read_results(scene_dir / "queries_gt.txt"), read_results(work / "results.txt")))
    row("localize", "queries localized, median error",
        f"{summary['num_localized']} / {summary['num_queries']}, {summary['median_t_cm']:.2f} cm / "
        f"{summary['median_r_deg']:.3f} deg", status="ok" if summary["num_localized"] else "FAIL")


def part_localize(sizes: Sizes, device_name: str) -> None:
    """``python -m benchmarks.localize``'s matching + PnP on random maps and its feature extraction, as rows."""
    command = [sys.executable, "-m", "benchmarks.localize", "--device", device_name, "--queries",
               str(sizes.localize_queries), "--sizes", *map(str, sizes.localize_sizes), "--extractors",
               *sizes.extractors, "--repeats", "3"]
    printed = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    keypoints = re.search(r"(\d+) query keypoints", printed).group(1)
    for line in printed.splitlines():
        cells = [cell.strip() for cell in line.strip().split("|")[1:-1]]
        if cells and re.fullmatch(r"[\d,]+", cells[0]):
            row("localize", f"random map of {cells[0]} points, {keypoints} keypoints: match / PnP / total",
                f"{cells[3]} / {cells[4]} / {cells[5]} ms, median (min)")
        elif line.startswith("feature extraction"):
            name = line.split()[2]
            row("localize", f"{name} extraction, 640x480", line.split(": ", 1)[-1].strip())


def run_child(part: str, sizes_name: str, device_name: str, work: str) -> None:
    sizes = GPU_SIZES if sizes_name == "gpu" else CPU_SIZES
    if part == "raster":
        part_raster(sizes, device_name)
    elif part == "build":
        part_build(sizes, device_name, Path(work))
    elif part == "localize":
        part_localize(sizes, device_name)
    else:
        raise SystemExit(f"unknown part {part!r}")


# ---- parent: runs the parts, collects the rows, prints the table ----------------------------------------------


def environment() -> tuple[bool, list[dict]]:
    """(CUDA usable, rows): torch, CUDA, GPU, triton, CPU; the import and config check of the CPU half."""
    import torch

    import gsff_plugin
    from gsff_plugin.config import BuildConfig
    from gsff_plugin.raster.weights import triton_available

    BuildConfig.preset("split")  # the configuration the builds use validates
    cuda = torch.cuda.is_available() and os.environ.get("GSFF_DEVICE_CHECK_CPU") != "1"
    rows = [{"part": "environment", "measure": "python, torch, gsff-plugin",
             "measured": f"{platform.python_version()}, torch {torch.__version__} (CUDA build "
                         f"{torch.version.cuda}), gsff-plugin {gsff_plugin.__version__}"}]
    if cuda:
        props = torch.cuda.get_device_properties(0)
        rows.append({"part": "environment", "measure": "GPU",
                     "measured": f"{props.name}, {props.total_memory / 2**30:.0f} GiB, {os.cpu_count()} CPU cores"})
    else:
        rows.append({"part": "environment", "measure": "GPU",
                     "measured": f"no CUDA GPU found: CPU half only ({os.cpu_count()} CPU cores)"})
        listed = nvidia_smi_gpus()
        if listed and os.environ.get("GSFF_DEVICE_CHECK_CPU") != "1":
            rows.append({"part": "environment", "measure": "GPU", "status": "FAIL",
                         "measured": f"nvidia-smi lists {listed} but torch sees no CUDA device: a CPU-only torch "
                                     "or a driver older than its CUDA build"})
    rows.append({"part": "environment", "measure": "triton",
                 "measured": "installed" if triton_available() else "not installed",
                 "status": "ok" if triton_available() or not cuda else "FAIL"})
    return cuda, rows


def nvidia_smi_gpus() -> str:
    """The GPU names nvidia-smi lists, '' where there is no nvidia-smi or it lists none."""
    if shutil.which("nvidia-smi") is None:
        return ""
    try:
        listed = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                                text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return ""
    if listed.returncode != 0:
        return ""
    return ", ".join(line.strip() for line in listed.stdout.splitlines() if line.strip())


def run_part(part: Part, limit: float, logs: Path) -> list[dict]:
    """Run one part under ``limit`` seconds; its ROW lines, or a FAIL row, plus its time row."""
    log = logs / f"{part.name.replace(' ', '_')}.log"
    clock = time.perf_counter()
    try:
        done = subprocess.run(part.command, cwd=ROOT, capture_output=True, text=True, timeout=limit)
        stdout, stderr, code = done.stdout, done.stderr, done.returncode
    except subprocess.TimeoutExpired as expired:
        stdout, stderr, code = _text(expired.stdout), _text(expired.stderr), None
    seconds = time.perf_counter() - clock
    log.write_text(f"$ {' '.join(part.command)}\n{stdout}\n--- stderr ---\n{stderr}")
    rows = [json.loads(line[len(ROW):]) for line in stdout.splitlines() if line.startswith(ROW)]
    if part.name == "gpu tests":
        rows += pytest_rows(stdout, code)
    elif code != 0:
        reason = f"timed out after {limit:.0f} s" if code is None else f"exit status {code}"
        tail = " ".join((stderr.strip() or stdout.strip()).splitlines()[-1:])[-200:]
        rows.append({"part": part.name, "measure": "error", "measured": f"{reason}: {tail} (log {log})",
                     "status": "FAIL"})
    rows.append({"part": part.name, "measure": "part time", "measured": f"{seconds:.1f} s",
                 "target": f"limit {limit:.0f} s", "status": "ok" if code == 0 else "FAIL"})
    return rows


def _text(value) -> str:
    return value.decode(errors="replace") if isinstance(value, bytes) else (value or "")


def pytest_rows(stdout: str, code: int | None) -> list[dict]:
    """The summary line of ``pytest -q -ra`` and its failed tests as rows; FAIL unless it passed and some ran."""
    lines = stdout.strip().splitlines()
    counts = re.compile(r"\d+ (passed|failed|skipped|errors?|deselected)")
    summary = next((line.strip("= ") for line in reversed(lines) if counts.search(line)), "no summary (see the log)")
    failed = [line.split(" ", 1)[1].split(" - ")[0] for line in lines if line.startswith(("FAILED", "ERROR"))]
    ran = re.search(r"\d+ passed", summary) is not None  # all skipped on a GPU machine: CUDA unusable to pytest
    rows = [{"part": "gpu tests", "measure": "pytest -m gpu", "measured": summary,
             "status": "ok" if code == 0 and ran else "FAIL"}]
    rows += [{"part": "gpu tests", "measure": "failed", "measured": name, "status": "FAIL"} for name in failed]
    return rows


def parts(cuda: bool, python: str, work: Path) -> list[Part]:
    sizes, device = ("gpu", "cuda") if cuda else ("cpu", "cpu")

    def child(name: str, max_s: float, min_s: float) -> Part:
        return Part(name, [python, "-m", "benchmarks.device_check", "--part", name, "--sizes", sizes, "--device",
                           device, "--work", str(work / name)], max_s, min_s)

    if not cuda:
        return [child("raster", 120, 20), child("build", 180, 30), child("localize", 120, 20)]  # a busy CI machine
    tests = Part("gpu tests", [python, "-m", "pytest", "-q", "-ra", "-m", "gpu", "-p", "no:cacheprovider"], 200, 60)
    return [tests, child("raster", 120, 45), child("build", 200, 60), child("localize", 80, 30)]


def table(rows: list[dict]) -> str:
    lines = ["| part | measure | measured | target | paper (RTX 4090) | status |", "|---|---|---|---|---|---|"]
    for r in rows:
        cells = [r.get(k, "") for k in ("part", "measure", "measured", "target", "paper")] + [r.get("status", "ok")]
        lines.append("| " + " | ".join(str(c).replace("|", "/") for c in cells) + " |")
    return "\n".join(lines)


def write_docs(path: Path, text: str) -> None:
    """Replace what lies between the device-check markers of ``path`` with ``text``."""
    from gsff_plugin.adapters.atomic import atomic_write_text

    old = path.read_text()
    if BEGIN not in old or END not in old:
        raise SystemExit(f"{path}: no {BEGIN} ... {END} markers to write the table between")
    head, rest = old.split(BEGIN, 1)
    atomic_write_text(path, f"{head}{BEGIN}\n{text}\n{END}{rest.split(END, 1)[1]}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write-docs", action="store_true", default=os.environ.get("GSFF_DEVICE_CHECK_WRITE_DOCS")
                        == "1", help="also write the table into --docs")
    parser.add_argument("--docs", type=Path, default=ROOT / "docs" / "GPU.md")
    parser.add_argument("--cpu", action="store_true", help="the CPU half even where a GPU is found")
    parser.add_argument("--budget-s", type=float, default=float(os.environ.get("GSFF_DEVICE_CHECK_BUDGET_S", 590)),
                        help="seconds for the whole run, from GSFF_DEVICE_CHECK_START (default 590)")
    parser.add_argument("--part", help=argparse.SUPPRESS)
    parser.add_argument("--sizes", choices=["gpu", "cpu"], help=argparse.SUPPRESS)
    parser.add_argument("--device", help=argparse.SUPPRESS)
    parser.add_argument("--work", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.part:
        run_child(args.part, args.sizes, args.device, args.work)
        return 0
    if args.cpu:
        os.environ["GSFF_DEVICE_CHECK_CPU"] = "1"

    start = float(os.environ.get("GSFF_DEVICE_CHECK_START", time.time()))
    deadline = start + args.budget_s
    logs = Path(os.environ.get("GSFF_DEVICE_CHECK_LOGS") or tempfile.mkdtemp(prefix="gsff-device-check-"))
    logs.mkdir(parents=True, exist_ok=True)
    cuda, rows = environment()
    install = os.environ.get("GSFF_DEVICE_CHECK_INSTALL")
    if install:
        rows.insert(0, {"part": "install", "measure": "Python environment", "measured": install})
    print(f"device check: {'CUDA GPU found' if cuda else 'no CUDA GPU found, running the CPU half only'}; "
          f"logs in {logs}", flush=True)
    with tempfile.TemporaryDirectory(prefix="gsff-device-check-work-") as work:
        todo = parts(cuda, sys.executable, Path(work))
        for index, part in enumerate(todo):
            reserve = sum(p.min_s for p in todo[index + 1:])
            limit = min(part.max_s, deadline - time.time() - reserve)
            if limit < part.min_s / 2:
                rows.append({"part": part.name, "measure": "not run", "measured": "out of the time budget",
                             "status": "FAIL"})
                continue
            print(f"device check: {part.name} (limit {limit:.0f} s)", flush=True)
            rows += run_part(part, limit, logs)
    failed = any(r.get("status") == "FAIL" for r in rows)
    rows.append({"part": "total", "measure": "elapsed (install included)", "measured": f"{time.time() - start:.0f} s",
                 "target": f"<= {args.budget_s:.0f} s", "status": "FAIL" if failed else "ok"})
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    text = f"Device check of {when} ({'GPU' if cuda else 'CPU half only'}):\n\n{table(rows)}"
    print(text)
    if args.write_docs:
        write_docs(args.docs, text)
        print(f"wrote the table into {args.docs}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
