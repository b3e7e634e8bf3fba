"""Reports (JSON, CSV, markdown) and plots (PNG) of pose errors (gsff_plugin.eval.report / .plots)."""

import csv
import json
import math

import matplotlib.image
import numpy as np
import pytest
from gsff_plugin.eval import metrics, plots, report

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def errors_of(t_err, r_err, unmatched=()):
    t_err, r_err = np.asarray(t_err, dtype=float), np.asarray(r_err, dtype=float)
    return metrics.PoseErrors(
        [f"q{i}" for i in range(len(t_err))], t_err, r_err, np.isfinite(t_err), list(unmatched)
    )


def test_error_colors_on_hand_cases():
    t = [0.1, 0.249, 0.25, 0.1, 0.3, 0.49, 0.49, 0.5, 0.01, math.inf]
    r = [1.0, 1.99, 1.0, 2.0, 4.9, 4.99, 5.0, 0.1, 30.0, 180.0]
    expected = ["green", "green", "yellow", "yellow", "yellow", "yellow", "red", "red", "red", "red"]
    assert plots.error_colors(np.array(t), np.array(r)).tolist() == expected


def test_principal_axes_span_the_plane_of_the_centres():
    # A symmetric 11 x 5 grid (100 m x 20 m) with +-10 cm of height: covariance diag(1100/11, ..., 0.01).
    x, y = np.meshgrid(np.linspace(-50, 50, 11), np.linspace(-10, 10, 5), indexing="ij")
    z = 0.1 * (-1.0) ** np.add.outer(np.arange(11), np.arange(5))
    grid = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    tilt = np.array([[0.6, 0.0, -0.8], [0.0, 1.0, 0.0], [0.8, 0.0, 0.6]])  # a rotation about y
    mean, axes = plots.principal_axes(grid @ tilt.T + [5, 6, 7])
    np.testing.assert_allclose(mean, grid.mean(axis=0) @ tilt.T + [5, 6, 7], atol=1e-12)
    np.testing.assert_allclose(np.abs(axes), np.abs(tilt.T[:2]), atol=1e-9)


def circle_scene(count=40):
    """Cameras on a 10 m circle looking outwards, estimates with growing errors, one query not localized."""
    gt, estimates = {}, {}
    for i, angle in enumerate(np.linspace(0, 2 * np.pi, count, endpoint=False)):
        R = np.array([[np.cos(angle), np.sin(angle), 0], [0, 0, -1], [-np.sin(angle), np.cos(angle), 0]])
        center = 10 * np.array([np.cos(angle), np.sin(angle), 0])
        gt[f"seq1/frame{i:05d}.png"] = np.block([[R, (-R @ center)[:, None]], [np.zeros((1, 3)), 1]])
        if i != 7:
            shifted = center + [0.02 * i, 0, 0]
            estimates[f"seq1/frame{i:05d}.png"] = np.block(
                [[R, (-R @ shifted)[:, None]], [np.zeros((1, 3)), 1]]
            )
    return gt, estimates


def test_plots_write_valid_pngs(tmp_path):
    gt, estimates = circle_scene()
    errors = metrics.compute_errors(gt, estimates)
    assert errors.localized.sum() == 39
    plots.plot_trajectory(gt, estimates, errors, tmp_path / "trajectory.png", title="circle")
    plots.plot_cumulative({"circle": errors, "copy": errors}, tmp_path / "curves.png")
    for name in ("trajectory.png", "curves.png"):
        data = (tmp_path / name).read_bytes()
        assert data.startswith(PNG_SIGNATURE)
        image = matplotlib.image.imread(tmp_path / name)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
        assert image[..., :3].std() > 0.05  # something is drawn
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "curves.png",
        "trajectory.png",
    ]  # no temporaries left


def test_json_has_the_issue_keys_and_null_for_inf(tmp_path):
    summary = metrics.summarize(
        errors_of([0.004, math.inf, math.inf], [0.5, 180, 180], unmatched=["stray.png"])
    )
    report.write_json(summary, tmp_path / "eval.json")
    loaded = json.loads((tmp_path / "eval.json").read_text())
    assert {"num_queries", "num_localized", "median_t_cm", "median_r_deg", "recall"} <= loaded.keys()
    assert loaded["num_queries"] == 3 and loaded["num_localized"] == 1 and loaded["num_unmatched"] == 1
    assert loaded["median_t_cm"] is None and loaded["median_r_deg"] == 180.0  # more than half not localized
    assert loaded["recall"] == pytest.approx(
        {"1cm1deg": 1 / 3, "2cm2deg": 1 / 3, "3cm3deg": 1 / 3, "5cm5deg": 1 / 3, "25cm2deg": 1 / 3,
         "50cm5deg": 1 / 3, "500cm10deg": 1 / 3}
    )  # fmt: skip
    assert loaded["unmatched"] == ["stray.png"]


def test_csv_rows_cover_every_query_and_unmatched_estimate(tmp_path):
    errors = errors_of([0.004, math.inf], [0.5, 180], unmatched=["stray.png"])
    report.write_csv({"stairs": errors}, tmp_path / "errors.csv")
    rows = list(csv.reader((tmp_path / "errors.csv").open()))
    assert rows == [
        list(report.CSV_COLUMNS),
        ["stairs", "q0", "localized", "0.004", "0.5"],
        ["stairs", "q1", "missing", "inf", "180.0"],
        ["stairs", "stray.png", "unmatched", "", ""],
    ]


def test_markdown_tables_in_the_paper_format():
    summaries = {
        "GreatCourt": metrics.summarize(errors_of([0.117, 0.05, 0.3], [0.08, 0.01, 0.5])),
        "ShopFacade": metrics.summarize(errors_of([0.029, 0.01, 0.9], [0.14, 0.01, 0.2])),
    }
    average = metrics.average(summaries)
    assert report.format_median(summaries["GreatCourt"]) == "11.7/0.08"
    assert report.format_median(average) == f"{(11.7 + 2.9) / 2:.1f}/{(0.08 + 0.14) / 2:.2f}"
    row = report.paper_row(summaries, average, label="ours").splitlines()
    assert row[0] == "|  | GreatCourt | ShopFacade | Average (cm/°) |"
    assert row[2] == "| ours | 11.7/0.08 | 2.9/0.14 | 7.3/0.11 |"
    table = report.scenes_table(summaries, average).splitlines()
    assert table[0].startswith("| scene | queries | localized | unmatched | median (cm/°) | 1cm1deg |")
    assert table[2].startswith("| GreatCourt | 3 | 3 | 0 | 11.7/0.08 | 0.0 |")
    assert table[-1].startswith("| **Average** |  |  |  | 7.3/0.11 |")
    # 50cm5deg: (3/3 + 2/3) / 2 (ShopFacade's 90 cm is out); 5m/10deg: all in.
    assert table[-1].endswith("| 83.3 | 100.0 |")
    assert len(report.scenes_table(summaries).splitlines()) == 4  # no average row without an average
