"""``gsff eval`` end to end: tables on stdout, JSON, CSV and PNGs, bad input as clear exit-2 errors."""

import csv
import json
from pathlib import Path

import pytest
from shared_data import PGT_7SCENES as PGT
from shared_data import needs_pgt

from gsff_plugin import logger
from gsff_plugin.cli import main


def write(path: Path, lines: list[str]) -> Path:
    path.write_text("".join(line + "\n" for line in lines))
    return path


@needs_pgt
def test_two_scenes_give_the_per_scene_table_and_average(tmp_path, capfd):
    scenes = ["stairs", "chess"]
    results = [str(PGT / "estimates" / "sfm" / "7scenes" / f"{scene}_hloc.txt") for scene in scenes]
    gt = [str(PGT / "pgt" / "sfm" / "7scenes" / f"{scene}_test.txt") for scene in scenes]
    out = tmp_path / "out"
    outputs = [
        "--json",
        str(out / "eval.json"),
        "--csv",
        str(out / "errors.csv"),
        "--plot",
        str(out / "plot.png"),
    ]
    code = main(["eval", "--results", *results, "--gt", *gt, "--names", *scenes, *outputs])
    assert code == 0
    stdout = capfd.readouterr().out
    table = [line.strip("|").split(" | ") for line in stdout.splitlines() if line.startswith("| scene |")
             or line.startswith("| stairs |")]  # fmt: skip
    stairs = dict(zip([cell.strip() for cell in table[0]], [cell.strip() for cell in table[1]], strict=True))
    assert stairs["queries"] == stairs["localized"] == "1000" and stairs["median (cm/°)"] == "2.9/0.80"
    assert stairs["5cm5deg"] == "72.0"  # the reference evaluator's 72.0 %
    assert "| median (cm/°) | 2.9/0.80 | 0.8/0.11 | 1.8/0.46 |" in stdout  # the paper's row
    report = json.loads((out / "eval.json").read_text())
    assert list(report["scenes"]) == scenes
    assert report["scenes"]["chess"]["recall"]["5cm5deg"] == 1.0
    assert report["average"]["recall"]["5cm5deg"] == pytest.approx((0.72 + 1.0) / 2)
    assert report["average"]["median_t_cm"] == pytest.approx(
        (report["scenes"]["stairs"]["median_t_cm"] + report["scenes"]["chess"]["median_t_cm"]) / 2
    )
    rows = list(csv.DictReader((out / "errors.csv").open()))
    assert len(rows) == 3000 and {row["status"] for row in rows} == {"localized"}
    assert sorted(path.name for path in out.glob("*.png")) == ["plot_chess.png", "plot_cumulative.png",
                                                              "plot_stairs.png"]  # fmt: skip


def test_one_scene_json_unmatched_names_and_extra_thresholds(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(logger, "propagate", True)  # let caplog see the package logger
    gt = write(
        tmp_path / "scene_test.txt", [f"seq-01/frame-{i:06d}.color.png 1 0 0 0 0 0 {i} 525" for i in range(4)]
    )
    results = write(
        tmp_path / "results.txt",
        [
            "seq-01/frame-000000.color.png 1 0 0 0 0 0 0",  # exact
            "seq-01/frame-000001.color.png 1 0 0 0 0.08 0 1",  # 8 cm off
            "seq-01/frame-000002.color.png 2 0 0 0 0 0 2",  # non-unit quaternion: normalised, exact
            "seq-09/frame-000000.color.png 1 0 0 0 0 0 0",  # no ground truth
        ],
    )
    code = main(["eval", "--results", str(results), "--gt", str(gt), "--thresholds", "10cm,1deg",
                 "--json", str(tmp_path / "eval.json")])  # fmt: skip
    assert code == 0
    stderr = caplog.text
    assert (
        "1 estimated name(s) match no ground-truth query" in stderr
        and "seq-09/frame-000000.color.png" in stderr
    )
    assert "not unit" in stderr and "seq-01/frame-000002.color.png" in stderr
    report = json.loads((tmp_path / "eval.json").read_text())
    assert report["num_queries"] == 4 and report["num_localized"] == 3 and report["num_unmatched"] == 1
    assert report["median_t_cm"] == pytest.approx(4.0)  # median of 0, 8, 0, inf cm
    assert report["recall"]["5cm5deg"] == 0.5 and report["recall"]["10cm1deg"] == 0.75
    assert list(report["recall"])[:7] == ["1cm1deg", "2cm2deg", "3cm3deg", "5cm5deg", "25cm2deg", "50cm5deg",
                                          "500cm10deg"]  # fmt: skip


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        ([], "holds no pose lines"),
        (["a.png 1 0 0 0 1 2"], "results.txt:1: expected 8 fields"),
        (["a.png 1 0 0 0 nan 2 3"], "results.txt:1: non-finite value"),
        (["b.png 1 0 0 0 1 2 3"], "none of the 1 estimated names matches"),
    ],
)
def test_bad_results_exit_with_code_2_and_a_clear_message(tmp_path, caplog, monkeypatch, lines, message):
    monkeypatch.setattr(logger, "propagate", True)
    gt = write(tmp_path / "gt_test.txt", ["a.png 1 0 0 0 0 0 0 525"])
    results = write(tmp_path / "results.txt", lines)
    assert (
        main(["eval", "--results", str(results), "--gt", str(gt), "--json", str(tmp_path / "eval.json")]) == 2
    )
    assert message in caplog.text
    assert not (tmp_path / "eval.json").exists()


def test_bad_arguments_are_usage_errors(tmp_path, capfd):
    gt = write(tmp_path / "gt_test.txt", ["a.png 1 0 0 0 0 0 0 525"])
    results = write(tmp_path / "results.txt", ["a.png 1 0 0 0 0 0 0"])
    with pytest.raises(SystemExit, match="one --gt for all results files or one per file"):
        main(["eval", "--results", str(results), str(results), "--gt", str(gt), str(gt), str(gt)])
    with pytest.raises(SystemExit, match="same name"):
        main(["eval", "--results", str(results), str(results), "--gt", str(gt)])
    with pytest.raises(SystemExit):
        main(["eval", "--results", str(results), "--gt", str(gt), "--thresholds", "10cm"])
    assert "e.g. 10cm,1deg" in capfd.readouterr().err
