"""Every benchmark script run as CI runs it: ``python -m benchmarks.NAME --smoke`` in a process of its own, judged
by what it printed (tables' headers and rows, numbers finite and in range, and where the script computes
something with a known answer, that answer). ``python -m benchmarks`` lists them all.

Scripts that need the shared data (``shared_data.DATA``) skip without it, the CUDA run without a GPU;
``device_check`` is run by tests/test_device_check.py.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from shared_data import DATA, SNOWMIKU_COLMAP, needs_snowmiku

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.stem for p in (ROOT / "benchmarks").glob("*.py") if p.stem not in ("__init__", "__main__",
                                                                                        "common"))
ELSEWHERE = {"device_check": "tests/test_device_check.py"}
SMOKED = {"accuracy", "aggregation_memory", "compact_maps", "confidence_gate", "distributed", "ground_truth_noise",
          "hloc_route", "index_poses", "localize", "matching_scale", "paired_queries", "raster", "sampling",
          "splitting", "throughput"}
pytestmark = pytest.mark.slow
NUMBER = r"[-+]?\d[\d,]*\.?\d*(?:e[-+]?\d+)?|inf|nan"


def run(name: str, *args, timeout: float = 240) -> str:
    """stdout of ``python -m benchmarks.NAME ARGS`` from the checkout's root (it must exit 0)."""
    done = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done.stdout


def numbers(text: str) -> list[float]:
    return [float(v.replace(",", "")) for v in re.findall(NUMBER, text)]


def table(text: str, header_start: str) -> tuple[list[str], list[list[str]]]:
    """The first markdown table whose header starts with ``header_start``: (header cells, row cells)."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(header_start))
    cells = [[c.strip() for c in line.strip().strip("|").split("|")] for line in lines[start:]]
    body = []
    for line, row in zip(lines[start + 2:], cells[2:], strict=False):
        if not line.startswith("|"):
            break
        body.append(row)
    return cells[0], body


def test_index_lists_every_script_with_its_docstring():
    printed = subprocess.run([sys.executable, "-m", "benchmarks"], cwd=ROOT, capture_output=True, text=True,
                             timeout=60, check=True).stdout
    listed = dict(re.findall(r"^  (\w+) +(.+)$", printed, re.MULTILINE))
    assert sorted(listed) == SCRIPTS
    assert listed["splitting"] == "Time split_gaussians on random Gaussians (default 1M, SH degree 3) on the CPU or " \
                                  "a given device."
    assert listed["distributed"].endswith("then the reduce's time as the number of views grows.")
    assert set(SCRIPTS) == SMOKED | set(ELSEWHERE)  # a new script needs its smoke run here


def test_accuracy(tmp_path):
    printed = run("accuracy", "--smoke", "--work", tmp_path, "--out", tmp_path / "smoke.md")
    assert "SplitGS-Loc + point refinement: skipped (aliked-t16 has no dense descriptors)" in printed
    section = printed.split("### synthetic-tiny-0")[1]
    header, rows = table(section, "| method ")
    assert header == ["method", "median cm / deg", "1cm/1deg", "5cm/5deg", "25cm/2deg", "points", "MB", "mapping s",
                      "ms/query", "many-to-one", "inliers"]
    by_label = {row[0]: row for row in rows}
    assert list(by_label) == ["SplitGS-Loc", "PlugGS-Loc", "Projection+Average", "NN upsampling",
                              "SfM map (HLoc-style)"]
    for label, row in by_label.items():
        t_cm, r_deg = numbers(row[1])
        recalls, points, megabytes = [float(v) for v in row[2:5]], int(row[5]), float(row[6])
        assert all(0 <= v <= 100 for v in recalls) and recalls[0] <= recalls[1]
        assert points > 0 and float(row[7]) > 0 and float(row[8]) > 0
        if label != "SfM map (HLoc-style)":  # the SfM map of 8 tiny views may localize nothing
            assert 0 < t_cm < 100 and 0 < r_deg < 20
            # map MB = xyz float64 + float16 ALIKED-t16 descriptors (64-D)
            assert megabytes == pytest.approx(points * (3 * 8 + 64 * 2) / 1e6, abs=0.006)
    assert (tmp_path / "smoke.md").read_text().startswith("## accuracy benchmark (smoke)")


def test_aggregation_memory():
    printed = run("aggregation_memory", "--smoke")
    gaussians, views, hits, entries = (int(v.replace(",", "")) for v in re.match(
        r"([\d,]+) Gaussians, (\d+) views, ([\d,]+) hits/view -> ([\d,]+) entries", printed).groups())
    assert (gaussians, views, hits, entries) == (100_000, 20, 10_000, 200_000)
    peak, model = (float(v) for v in re.search(r"measured peak added: (\S+) MiB   model: (\S+) MiB", printed).groups())
    assert model == pytest.approx((24 * entries + 48 * gaussians + 40 * hits) / 2**20, abs=0.05)
    assert 0.3 * model < peak < 4 * model
    final = float(re.search(r"final weight sets: +(\S+) MiB", printed).group(1))
    assert final == pytest.approx((12 * entries + 20 * gaussians) / 2**20, abs=0.05)


def test_compact_maps(tmp_path):
    printed = run("compact_maps", "--smoke", "--work", tmp_path, "--plot", tmp_path / "compact.png")
    header, rows = table(printed, "| map ")
    assert header[:3] == ["map", "codec", "descriptors.h5 MB"]
    assert [row[:2] for row in rows] == [["plug", "float16"], ["plug", "pq16"]]
    float16, pq16 = rows
    assert float(pq16[2]) < float(float16[2]) / 4  # 16 code bytes and 12 of position against 256 + 24 a point
    assert float16[4] == "1 / 1" and 0.5 < numbers(pq16[4])[0] < 1 and float16[9] == "-"
    wins, losses, p_value = numbers(pq16[9])
    assert wins + losses <= 2 and p_value == (0.5 if {wins, losses} == {0, 2} else 1.0)  # 2 queries: 2/4 or all
    for row in rows:
        t_cm, r_deg = numbers(row[5])
        assert 0 < t_cm < 50 and 0 < r_deg < 5
    assert (tmp_path / "compact.png").stat().st_size > 1000


def test_confidence_gate(tmp_path):
    both = run("confidence_gate", "--smoke", "--work", tmp_path, "--descriptors", "float16", "pq16", timeout=480)
    printed, compressed = both.split("\n\nmaps in pq16\n")
    header, rows = table(printed, "| group ")
    assert header[:3] == ["group", "n", "num_matches"]
    groups = {row[0]: row for row in rows}
    assert {"true, right pose", "noise", "grey", "wrong-images map", "tiny-map map"} <= set(groups)
    assert int(groups["true, right pose"][1]) >= 1  # the tiny room's queries are localized
    rates = re.findall(r"(\d+) / (\d+) = ([\d.]+) %", printed)
    assert len(rates) == 2
    for accepted, total, percent in rates:
        assert 0 <= int(accepted) <= int(total) and float(percent) == pytest.approx(
            100 * int(accepted) / max(int(total), 1), abs=0.05)
    for source in ("noise", "grey"):  # the gate turns down every pose PnP gives a generated image
        line = re.search(rf"  - {source}: (\d+) / (\d+) foreign poses accepted", printed)
        poses = int(groups[source][1])
        assert (int(line[1]), int(line[2])) == (0, poses) if poses else line is None
    # the same pairs on the maps compressed to pq16, in records of their own: the float16 scoring is unchanged
    assert printed.startswith("maps in float16\n") and "maps in" not in compressed
    assert compressed != printed.split("\n", 1)[1]  # the decoded descriptors match otherwise
    assert re.search(r"false-positive rate: \d+ / 7 = .* \(7 foreign pairs in all;", compressed)
    assert json.loads((tmp_path / "maps" / "demo-pq16" / "build.json").read_text())["descriptor_codec"] == "pq16"
    assert sorted(p.name for p in tmp_path.glob("records*.jsonl")) == ["records-pq16.jsonl", "records.jsonl"]
    assert run("confidence_gate", "--smoke", "--work", tmp_path, "--rescore") == printed + "\n"


def test_distributed(tmp_path):
    pytest.importorskip("ray", reason="ray is not installed: pip install -e '.[distributed]'")
    printed = run("distributed", "--smoke", "--work", tmp_path, timeout=300)
    _, runs = table(printed, "| run ")
    assert [row[0] for row in runs] == ["single process (no Ray)", "Ray, 1 worker(s)"]
    assert all(float(row[1]) > 0 and float(row[2]) > 0 for row in runs)
    point, track = numbers(runs[1][4])
    assert point < 1e-4 and track < 1e-2  # the Ray build is the single-process map up to summation order
    _, reduce = table(printed, "| views ")
    views, chunks, sets_s, sums_s, entries = reduce[0]
    assert (int(views), int(chunks), int(entries)) == (64, 2, 64 * 1000)  # chunks of 32, 10k Gaussians / 10 hits
    assert float(sets_s) >= 0 and float(sums_s) >= 0


def test_ground_truth_noise(tmp_path):
    from gsff_plugin.adapters import write_results

    rng = np.random.default_rng(0)
    centres = rng.uniform(-2, 2, (13, 3))
    offsets_a, offsets_b = 0.01 * rng.standard_normal((13, 3)), 0.03 * rng.standard_normal((13, 3))
    names = [f"q{i:02d}.jpg" for i in range(13)]

    def poses(offsets):
        found = {}
        for name, centre in zip(names, centres + offsets, strict=True):
            pose = np.eye(4)
            pose[:3, 3] = -centre  # identity rotation: t = -C
            found[name] = pose
        return found

    for label, offsets in (("gt", np.zeros((13, 3))), ("a", offsets_a), ("b", offsets_b)):
        write_results(tmp_path / f"{label}.txt", poses(offsets))
    printed = run("ground_truth_noise", "--gt", tmp_path / "gt.txt", "--gt-format", "hloc", "--a",
                  f"split={tmp_path / 'a.txt'}", "--b", f"sfm={tmp_path / 'b.txt'}", "--plain", "--trials", 1000)
    errors_a, errors_b = np.linalg.norm(offsets_a, axis=1), np.linalg.norm(offsets_b, axis=1)
    distances = numbers(re.search(r"rms distance cm \(means\): (.*)", printed).group(1))
    expected = [math.sqrt(np.mean(e**2)) * 100 for e in (errors_a, errors_b, np.linalg.norm(offsets_a - offsets_b,
                                                                                              axis=1))]
    assert distances == pytest.approx(expected, abs=1e-3)
    measured = re.search(r"median centre error cm split (\S+), sfm (\S+); split lower on (\d+) of 13", printed)
    assert float(measured.group(1)) == pytest.approx(100 * np.median(errors_a), abs=1e-3)
    assert float(measured.group(2)) == pytest.approx(100 * np.median(errors_b), abs=1e-3)
    assert int(measured.group(3)) == int((errors_a < errors_b).sum())
    for probability in re.findall(r"with probability (\S+)", printed):
        assert 0 <= float(probability) <= 1


VENDOR = ROOT.parent / "shared" / "vendor"


@pytest.mark.skipif(not (VENDOR / "hloc").is_dir(), reason="hloc is not beside the checkout (../shared/vendor/hloc)")
def test_hloc_route(tmp_path):
    printed = run("hloc_route", "--smoke", "--work", tmp_path, timeout=1200)
    header, rows = table(printed, "| map ")
    assert header == ["map", "median cm / deg", "1cm/1deg", "5cm/5deg", "features.h5 MB", "sparse/ MB",
                      "descriptors.h5 MB", "folder MB", "match + localize ms/query"]
    by_label = {row[0]: row for row in rows}
    assert list(by_label) == ["gsff", "sfm"]
    # the README's hloc route on this scene's map measured 1.6 to 3.8 cm on three of the four queries
    t_cm, r_deg = numbers(by_label["gsff"][1])
    assert 0 < t_cm < 6 and 0 < r_deg < 3
    (sfm_dir,) = tmp_path.glob("sfm-*")
    for label, folder in (("gsff", tmp_path / "tiny-map"), ("sfm", sfm_dir)):  # the sizes are the files'
        assert float(by_label[label][4]) == pytest.approx((folder / "features.h5").stat().st_size / 1e6, abs=0.006)
        assert float(by_label[label][6]) == pytest.approx((folder / "descriptors.h5").stat().st_size / 1e6, abs=0.006)
    paired = re.findall(r"sfm against gsff: lower (\w+) error on (\d+), higher on (\d+) \(sign test p = (\S+)\)",
                        printed)
    assert [kind for kind, *_ in paired] == ["translation", "rotation"]
    for _, wins, losses, p in paired:
        assert int(wins) + int(losses) <= 4 and 0 < float(p) <= 1


def test_localize():
    printed = run("localize", "--smoke")
    header, rows = table(printed, "| map size ")
    assert header[0] == "map size" and header[-1] == "inliers"
    (row,) = rows
    assert row[:2] == ["10,000", "cpu"]
    low, high = (int(v) for v in re.fullmatch(r"(\d+)-(\d+) %", row[7]).groups())
    assert 30 <= low <= high <= 60
    inliers = int(row[8])  # the keypoints that are projections of map points, nearly all found
    assert 0.9 * (1 - high / 100) * 2048 <= inliers <= (1 - low / 100) * 2048 + 1
    assert all(0 < v < 60_000 for cell in row[2:7] for v in numbers(cell))
    extraction = re.search(r"feature extraction +disk on cpu, 640x480: detect 2048 (.*) ms, describe 10k points (.*) "
                           r"ms", printed)
    assert all(0 < v < 120_000 for v in numbers(extraction.group(1)) + numbers(extraction.group(2)))


def test_index_poses(tmp_path):
    from gsff_plugin.adapters.map_io import read_map

    printed = run("index_poses", "--smoke", "--work", tmp_path)
    assert re.search(r"^smoke-plug: 16,384 points and 2,000 distractors from features.h5; gsff compress with 64 "
                     r"lists", printed, re.MULTILINE)
    assert re.search(r"^smoke-plug-distractors-ivf: 18,384 points, 64 lists \(stored\); read ", printed,
                     re.MULTILINE)
    base, combined = read_map(tmp_path / "smoke-plug"), read_map(tmp_path / "smoke-plug-distractors-ivf")
    assert np.array_equal(combined.xyz[:16384], base.xyz) and np.array_equal(combined.descriptors[:16384],
                                                                             base.descriptors)
    extent = (base.xyz.max(axis=0) - base.xyz.min(axis=0)).max()
    assert (combined.xyz[16384:] - base.xyz.mean(axis=0) > 999 * extent).all()  # every distractor far away
    assert combined.coarse is not None and len(combined.coarse) == 64
    header, rows = table(printed, "| matcher ")
    assert header == ["matcher", "median cm / deg", "5cm5deg %", "25cm2deg %", "match ms", "NN recall %",
                      "wins / losses vs exact"]
    assert [row[0] for row in rows] == ["exact", "ivf 1", "ivf 64"]
    exact, one, every = rows
    # All 64 lists probed: the exact matcher's matches, so its poses to the digit.
    assert every[1:4] == exact[1:4] and every[5] == exact[5] == "100.0" and every[6] == "0 / 0 (p 1.000)"
    assert 5 < float(one[5]) < 100
    t_cm, r_deg = numbers(exact[1])
    assert 0 < t_cm < 50 and 0 < r_deg < 5
    assert all(0 < float(row[4]) < 60_000 for row in rows)


def test_matching_scale():
    printed = run("matching_scale", "--smoke")
    header, rows = table(printed, "| points ")
    assert header == ["points", "matcher", "nprobe", "match ms", "recall %", "train s", "load s", "RSS MiB"]
    assert [row[:3] for row in rows] == [["20,000", "exact", "-"], ["20,000", "ivf 512", "2"],
                                         ["20,000", "ivf 512", "8"]]
    recalls = [float(row[4]) for row in rows]
    assert recalls[0] == 100.0 and 50 <= recalls[1] <= recalls[2] <= 100.0  # more lists probed find more
    assert all(0 < float(row[3]) < 60_000 and float(row[7]) > 0 for row in rows)


@needs_snowmiku
def test_paired_queries(tmp_path):
    from gsff_plugin.adapters.real_scenes import prepare_snowmiku_colmap

    from gsff_plugin.config import BuildConfig, RunSettings
    from gsff_plugin.pipelines.build import build_map

    scene = prepare_snowmiku_colmap(tmp_path / "scene", SNOWMIKU_COLMAP, map_every=16)
    build_map(scene.colmap_dir, scene.images_dir, scene.gaussians, tmp_path / "map", run=RunSettings(device="cpu"),
              config=BuildConfig.preset("split", register={"extractor": "aliked-t16"}))
    printed = run("paired_queries", "--smoke", "--data", DATA, "--run", f"a={tmp_path / 'map'}", "--run",
                  f"b={tmp_path / 'map'}:refine_iterations=0")
    _, rows = table(printed, "| run ")
    assert [row[0] for row in rows] == ["a", "b"]
    assert all(row[3] == "2/2" for row in rows)
    t_cm, r_deg = numbers(rows[0][1])
    assert 0 < t_cm < 50 and 0 < r_deg < 5
    # ALIKED has no dense descriptors: no refinement either way, the same poses query by query
    assert "b against a (2 queries): lower translation error on 0, higher on 0" in printed
    assert "median ratio 1.000" in printed


def test_raster():
    printed = run("raster", "--smoke")
    row = next(line.split() for line in printed.splitlines() if line.split()[:2] == ["torch", "320x240"])
    assert int(row[2]) == 10_000 and float(row[3]) > 0 and int(row[-1]) > 0  # hits
    oracle = re.search(r"(\d+) hits, oracle (\d+), same Gaussians: (\w+), largest weight difference (\S+)", printed)
    assert oracle.group(1) == oracle.group(2) and int(oracle.group(1)) > 0 and oracle.group(3) == "yes"
    assert float(oracle.group(4)) < 1e-5


@pytest.mark.gpu
def test_raster_on_the_gpu(gpu_device):
    """The CUDA path (torch, and Triton where installed): every backend's row has hits, the reference agrees."""
    printed = run("raster", "--smoke", "--device", gpu_device.type)
    rows = [line.split() for line in printed.splitlines() if line.split()[1:2] == ["320x240"]]
    assert {row[0] for row in rows} >= {"torch"} and all(int(row[-1]) > 0 for row in rows)
    assert "same Gaussians: yes" in printed


def test_sampling():
    printed = run("sampling", "--smoke")
    kept = int(re.search(r"kept ([\d,]+)", printed).group(1).replace(",", ""))
    assert 0 < kept <= 1024
    assert float(re.search(r"largest distance difference (\S+)", printed).group(1)) == 0.0  # both kNN exact


def test_splitting():
    printed = run("splitting", "--smoke")
    best, median, children = re.search(r"best (\S+) s, median (\S+) s, ([\d,]+) children", printed).groups()
    assert 0 < float(best) <= float(median) < 60 and children == "30,000"  # three children per Gaussian


def test_throughput():
    printed = run("throughput", "--smoke")
    low, median, kept = re.search(r"refinement of 2000 points: (\d+) / (\d+) ms min / median, (\d+) kept",
                                  printed).groups()
    assert 0 < int(low) <= int(median) < 60_000
    assert 1800 <= int(kept) <= 2000  # each point's descriptor is a pixel's within 1 px, plus small noise
