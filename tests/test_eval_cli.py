"""``gsff eval`` end to end: tables on stdout, JSON, CSV and PNGs, bad input as clear exit-2 errors."""

import csv
import json
from pathlib import Path

import pycolmap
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
        (["a.png 1 0 0 0 1 2"], "results.txt:1: expected 8 fields"),
        (["a.png 1 0 0 0 1 2 3 0.1 x"], "results.txt:1: bad number"),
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


def test_bad_arguments_are_usage_errors(tmp_path, capfd, caplog, monkeypatch):
    monkeypatch.setattr(logger, "propagate", True)
    gt = write(tmp_path / "gt_test.txt", ["a.png 1 0 0 0 0 0 0 525"])
    results = write(tmp_path / "results.txt", ["a.png 1 0 0 0 0 0 0"])
    assert main(["eval", "--results", str(results), str(results), "--gt", str(gt), str(gt), str(gt)]) == 2
    assert "one --gt for all results files or one per file (2), not 3" in caplog.text
    assert main(["eval", "--results", str(results), str(results), "--gt", str(gt), "--queries", *[str(gt)] * 3]) == 2
    assert "one --queries for all results files or one per file (2), not 3" in caplog.text
    assert main(["eval", "--results", str(results), str(results), "--gt", str(gt)]) == 2
    assert "same name" in caplog.text
    with pytest.raises(SystemExit):
        main(["eval", "--results", str(results), "--gt", str(gt), "--thresholds", "10cm"])
    assert "e.g. 10cm,1deg" in capfd.readouterr().err


def colmap_model(folder: Path, names: list[str]) -> Path:
    """A COLMAP model (binary) with one image per name, image i at camera centre (0, 0, -i): t = (0, 0, i)."""
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240])
    camera.camera_id = 1
    reconstruction.add_camera_with_trivial_rig(camera)
    for i, name in enumerate(names):
        image = pycolmap.Image(name=name, camera_id=1, image_id=i + 1)
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(), [0, 0, i]))
    folder.mkdir()
    reconstruction.write(folder)
    return folder


def eval_json(tmp_path: Path, *args: str) -> tuple[int, dict | None]:
    out = tmp_path / "eval.json"
    out.unlink(missing_ok=True)
    code = main(["eval", *args, "--json", str(out)])
    return code, json.loads(out.read_text()) if out.exists() else None


def test_queries_score_only_the_listed_images(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(logger, "propagate", True)
    gt = write(tmp_path / "gt_test.txt", [f"{name} 1 0 0 0 0 0 0 525" for name in "abcd"])
    results = write(tmp_path / "results.txt", [
        "a 1 0 0 0 0 0 0",  # exact
        "b 1 0 0 0 0.08 0 0",  # 8 cm off
        "d 1 0 0 0 0 0 0",  # ground truth, not listed: ignored
    ])  # fmt: skip
    queries = write(tmp_path / "queries.txt", ["b PINHOLE 640 480 500 500 320 240", "a PINHOLE 640 480 500 500 320 240",
                                               "c PINHOLE 640 480 500 500 320 240"])  # fmt: skip
    code, report = eval_json(tmp_path, "--results", str(results), "--gt", str(gt), "--queries", str(queries))
    assert code == 0
    assert report["num_queries"] == 3 and report["num_localized"] == 2 and report["unmatched"] == ["d"]
    assert report["recall"]["5cm5deg"] == pytest.approx(1 / 3) and report["recall"]["25cm2deg"] == pytest.approx(2 / 3)
    assert report["median_t_cm"] == pytest.approx(8.0)  # median of 0, 8, inf cm
    names = write(tmp_path / "names.txt", ["c", "d"])  # a plain list of names
    code, report = eval_json(tmp_path, "--results", str(results), "--gt", str(gt), "--queries", str(names))
    assert code == 0 and report["num_queries"] == 2 and report["num_localized"] == 1
    assert report["recall"]["1cm1deg"] == 0.5 and sorted(report["unmatched"]) == ["a", "b"]
    unknown = write(tmp_path / "unknown.txt", ["a", "z"])
    code, report = eval_json(tmp_path, "--results", str(results), "--gt", str(gt), "--queries", str(unknown))
    assert code == 2 and report is None
    assert "unknown.txt: 1 of the 2 listed queries have no pose in the ground truth" in caplog.text
    assert "(e.g. 'z')" in caplog.text


def test_queries_leave_the_training_views_of_a_colmap_model_out(tmp_path, caplog, monkeypatch):
    """The README's example: the ground truth is a COLMAP model of every view, results exist for the queries."""
    monkeypatch.setattr(logger, "propagate", True)
    train, query = [f"train/{i}.png" for i in range(3)], [f"query/{i}.png" for i in range(2)]
    gt = colmap_model(tmp_path / "gt", train + query)
    results = write(tmp_path / "results.txt", ["query/0.png 1 0 0 0 0 0 3", "query/1.png 1 0 0 0 0 0 4"])
    queries = write(tmp_path / "queries.txt", query)
    code, report = eval_json(tmp_path, "--results", str(results), "--gt", str(gt))
    assert code == 0 and report["num_queries"] == 5 and report["recall"]["1cm1deg"] == pytest.approx(0.4)
    assert "scoring all 5 registered images of this COLMAP model, training views included" in caplog.text
    code, report = eval_json(tmp_path, "--results", str(results), "--gt", str(gt), "--queries", str(queries))
    assert code == 0 and report["num_queries"] == 2 and report["recall"]["1cm1deg"] == 1.0
    assert report["median_t_cm"] == pytest.approx(0.0)


def test_empty_results_score_zero_when_the_queries_are_known(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(logger, "propagate", True)
    empty = write(tmp_path / "results.txt", [])
    gt = write(tmp_path / "gt_test.txt", [f"{name} 1 0 0 0 0 0 0 525" for name in "abc"])
    code, report = eval_json(tmp_path, "--results", str(empty), "--gt", str(gt))
    assert code == 0 and report["num_queries"] == 3 and report["num_localized"] == 0
    assert set(report["recall"].values()) == {0.0} and report["median_t_cm"] is None  # inf
    model = colmap_model(tmp_path / "gt", ["train/0.png", "query/0.png", "query/1.png"])
    code, report = eval_json(tmp_path, "--results", str(empty), "--gt", str(model))
    assert code == 2 and report is None and "pass --queries LIST" in caplog.text
    queries = write(tmp_path / "queries.txt", ["query/0.png", "query/1.png"])
    code, report = eval_json(tmp_path, "--results", str(empty), "--gt", str(model), "--queries", str(queries))
    assert code == 0 and report["num_queries"] == 2 and report["recall"]["500cm10deg"] == 0.0


@needs_pgt
def test_dsac_estimates_with_base_names_score_as_with_full_names(tmp_path, caplog, monkeypatch):
    """DSAC*'s 10-column file, names cut to hloc's basenames, scored on the seq-03 queries of chess."""
    monkeypatch.setattr(logger, "propagate", True)
    lines = (PGT / "estimates" / "sfm" / "7scenes" / "chess_dsac_rgb.txt").read_text().splitlines()
    seq03 = [line for line in lines if line.startswith("seq-03/")]
    full = write(tmp_path / "full.txt", seq03)
    base = write(tmp_path / "base.txt", [line.removeprefix("seq-03/") for line in seq03])
    queries = write(tmp_path / "queries.txt", [line.split()[0] for line in seq03])
    gt = str(PGT / "pgt" / "sfm" / "7scenes" / "chess_test.txt")
    code, expected = eval_json(tmp_path, "--results", str(full), "--gt", gt, "--queries", str(queries))
    assert code == 0 and expected["num_queries"] == expected["num_localized"] == len(seq03) == 1000
    code, report = eval_json(tmp_path, "--results", str(base), "--gt", gt, "--queries", str(queries))
    assert code == 0 and report == expected
    assert "ignored up to 2 extra numeric column(s)" in caplog.text and "matched 1000 result name(s)" in caplog.text
    code, report = eval_json(tmp_path, "--results", str(base), "--gt", gt)  # seq-03 and seq-05: ambiguous
    assert code == 2 and report is None
    assert "result 'frame-000000.color.png' is the end of 2 ground-truth names" in caplog.text


def test_outputs_that_would_overwrite_an_input_are_refused_before_work(tmp_path, caplog, monkeypatch):
    monkeypatch.setattr(logger, "propagate", True)
    results = write(tmp_path / "results.txt", ["a.png 1 0 0 0 0 0 0"])
    gt = write(tmp_path / "gt_test.txt", ["a.png 1 0 0 0 0 0 0 525"])
    queries = write(tmp_path / "queries.txt", ["a.png"])
    model = colmap_model(tmp_path / "model", ["a.png"])
    (tmp_path / "sub").mkdir()
    (tmp_path / "link.txt").symlink_to(results)
    inputs = {path: path.read_bytes() for path in (results, gt, queries, model / "images.bin")}
    base = ["eval", "--results", str(results), "--gt", str(gt), "--queries", str(queries)]
    cases = [
        (["--json", str(tmp_path / "sub" / ".." / "results.txt")], "--json", f"results file (--results) {results}"),
        (["--json", str(tmp_path / "link.txt")], "--json", f"results file (--results) {results}"),
        (["--plot", str(gt)], "--plot", f"ground truth (--gt) {gt}"),
        (["--csv", str(queries)], "--csv", f"query list (--queries) {queries}"),
        (["--plot", str(tmp_path / "gt_test.png")], "--plot", f"ground truth (--gt) {gt}"),
    ]
    (tmp_path / "gt_test_cumulative.png").symlink_to(gt)  # --plot X.png also writes X_cumulative.png
    for extra, option, target in cases:
        caplog.clear()
        assert main(base + extra) == 2, extra
        assert f"{option} " in caplog.text and f" is the {target}; an output never replaces" in caplog.text, caplog.text
    caplog.clear()
    assert main(["eval", "--results", str(results), "--gt", str(model), "--json", str(model / "images.bin")]) == 2
    assert f"--json {model / 'images.bin'} would replace a file of the ground truth (--gt) {model}" in caplog.text
    caplog.clear()
    assert main(base + ["--json", str(tmp_path / "sub")]) == 2
    assert f"--json {tmp_path / 'sub'}: is a folder; give a file name" in caplog.text
    caplog.clear()
    assert main(base + ["--json", str(results / "eval.json")]) == 2
    assert f"{results} is a file, not a folder" in caplog.text
    caplog.clear()
    assert main(base + ["--json", str(tmp_path / "same.json"), "--csv", str(tmp_path / "same.json")]) == 2
    assert "--csv" in caplog.text and "is also --json" in caplog.text
    assert {path: path.read_bytes() for path in inputs} == inputs
    assert sorted(path.name for path in tmp_path.iterdir()) == sorted(
        ["results.txt", "gt_test.txt", "queries.txt", "model", "sub", "link.txt", "gt_test_cumulative.png"]
    )
