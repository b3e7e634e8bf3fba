"""Pose errors, medians and recall (gsff_plugin.eval.metrics): hand cases and the community's numbers."""

import math
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from gsff_plugin.eval import metrics, readers
from shared_data import PGT_7SCENES as PGT
from shared_data import needs_pgt

from gsff_plugin.errors import NameMismatchError


def pose(R: np.ndarray, center: np.ndarray) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3] = R
    matrix[:3, 3] = -R @ center
    return matrix


def test_errors_of_hand_made_poses():
    R0 = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    gt = {
        "a": pose(R0, np.array([1.0, 2.0, 3.0])),
        "b": pose(np.eye(3), np.zeros(3)),
        "c": pose(R0, np.ones(3)),
    }
    # a: centre moved by (3.6, 4.8, 0) cm = 6 cm and turned by 1.5 deg about the optical axis; b: exact;
    # c: no estimate; "extra": no ground truth.
    turn = cv2.Rodrigues(np.array([0.0, 0.0, math.radians(1.5)]))[0]
    estimates = {
        "a": pose(turn @ R0, np.array([1.036, 2.048, 3.0])),
        "b": pose(np.eye(3), np.zeros(3)),
        "extra": pose(np.eye(3), np.zeros(3)),
    }
    errors = metrics.compute_errors(gt, estimates)
    assert errors.names == ["a", "b", "c"]
    np.testing.assert_allclose(errors.t_err[:2], [0.06, 0.0], atol=1e-12)
    np.testing.assert_allclose(errors.r_err[:2], [1.5, 0.0], atol=1e-6)
    assert errors.t_err[2] == math.inf and errors.r_err[2] == 180.0
    assert errors.localized.tolist() == [True, True, False]
    assert errors.unmatched == ["extra"]
    summary = metrics.summarize(errors)
    assert summary["num_queries"] == 3 and summary["num_localized"] == 2 and summary["num_unmatched"] == 1
    assert summary["unmatched"] == ["extra"]
    assert summary["median_t_cm"] == pytest.approx(6.0) and summary["median_r_deg"] == pytest.approx(1.5)
    assert summary["recall"]["5cm5deg"] == pytest.approx(1 / 3)  # b only; c counts in the denominator
    assert summary["recall"]["25cm2deg"] == pytest.approx(2 / 3)


def test_rotation_error_of_half_turns_is_clipped_not_nan():
    flip = np.diag([1.0, -1.0, -1.0])
    noisy = flip * (1 + 1e-15)  # trace - 1 slightly below -2: the cosine must be clipped
    np.testing.assert_allclose(metrics.rotation_errors_deg(np.eye(3)[None], noisy[None]), [180.0])


def test_no_matching_name_at_all_is_a_name_mismatch():
    gt = {"seq-01/frame-000000.color.png": np.eye(4)}
    with pytest.raises(NameMismatchError, match="frame-000000.color.png"):
        metrics.compute_errors(gt, {"frame-000000.color.png": np.eye(4)}, label="stairs")


def test_recall_is_strict_and_over_all_queries():
    errors = metrics.PoseErrors(
        names=list("abcde"),
        t_err=np.array([0.01, 0.009, 0.3, 4.9, math.inf]),
        r_err=np.array([0.5, 0.99, 1.0, 9.99, 180.0]),
        localized=np.array([True, True, True, True, False]),
        unmatched=[],
    )
    values = metrics.recall(errors, metrics.HLOC_THRESHOLDS)
    assert values["1cm1deg"] == pytest.approx(1 / 5)  # a is at exactly 1 cm: out
    assert values["50cm5deg"] == pytest.approx(3 / 5)
    assert values["500cm10deg"] == pytest.approx(4 / 5)


def test_recall_by_group_counts_each_groups_queries_only():
    errors = metrics.PoseErrors(
        names=list("abcde"), t_err=np.array([0.01, 0.2, 0.03, 0.04, math.inf]),
        r_err=np.array([1.0, 1.0, 6.0, 1.0, 180.0]), localized=np.array([True, True, True, True, False]), unmatched=[],
    )
    groups = {"a": "close", "b": "away", "c": "away", "d": "between", "e": "between", "x": "close"}  # x: no query
    by_group = metrics.recall_by_group(errors, groups, metrics.Threshold(0.05, 5.0))
    assert by_group == {"away": 0.0, "between": 0.5, "close": 1.0}


def test_threshold_keys_and_parsing():
    assert [t.key for t in metrics.HLOC_THRESHOLDS] == [
        "1cm1deg", "2cm2deg", "3cm3deg", "5cm5deg", "25cm2deg", "50cm5deg", "500cm10deg",
    ]  # fmt: skip
    assert metrics.parse_threshold("10cm,1deg") == metrics.Threshold(0.1, 1.0)
    assert metrics.parse_threshold("0.5m,5deg").key == "50cm5deg"
    assert metrics.parse_threshold("25cm2deg").key == "25cm2deg"
    assert metrics.parse_threshold("5mm/0.5deg").key == "0.5cm0.5deg"
    for bad in ("10,1deg", "10cm", "10cm,1rad", "abc"):
        with pytest.raises(ValueError, match="e.g. 10cm,1deg"):
            metrics.parse_threshold(bad)
    extra = metrics.all_thresholds(
        [metrics.parse_threshold("10cm,1deg"), metrics.parse_threshold("0.25m,2deg")]
    )
    assert [t.key for t in extra][-2:] == ["500cm10deg", "10cm1deg"]


def test_average_is_the_mean_of_scene_medians_and_recalls():
    scenes = {
        "x": {"median_t_cm": 2.0, "median_r_deg": 0.1, "recall": {"5cm5deg": 1.0, "1cm1deg": 0.5}},
        "y": {"median_t_cm": 5.0, "median_r_deg": 0.3, "recall": {"5cm5deg": 0.5, "1cm1deg": 0.0}},
    }
    average = metrics.average(scenes)
    assert average["median_t_cm"] == pytest.approx(3.5) and average["median_r_deg"] == pytest.approx(0.2)
    assert average["recall"] == pytest.approx({"5cm5deg": 0.75, "1cm1deg": 0.25})


def oracle_errors(gt_file: Path, estimates_file: Path) -> tuple[np.ndarray, np.ndarray]:
    """Errors (cm, deg) straight from the raw lines, the reference evaluator's way (pycolmap + cv2.Rodrigues).

    Camera-to-world poses, rotation error = |Rodrigues(R_est R_gt^T)|, extra columns ignored, a missing
    estimate = inf in both.
    """

    def camera_to_world(fields):
        q = np.array(fields[1:5], dtype=float)
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(q[[1, 2, 3, 0]] / np.linalg.norm(q)),
                                          np.array(fields[5:8], dtype=float))  # fmt: skip
        world_from_cam = cam_from_world.inverse()
        return world_from_cam.rotation.matrix(), world_from_cam.translation

    estimates = {line.split()[0]: line.split() for line in estimates_file.read_text().splitlines()}
    t_cm, r_deg = [], []
    for line in gt_file.read_text().splitlines():
        fields = line.split()
        if fields[0] not in estimates:
            t_cm.append(math.inf)
            r_deg.append(math.inf)
            continue
        r_gt, c_gt = camera_to_world(fields)
        r_est, c_est = camera_to_world(estimates[fields[0]])
        t_cm.append(100 * np.linalg.norm(c_gt - c_est))
        r_deg.append(math.degrees(np.linalg.norm(cv2.Rodrigues(r_est @ r_gt.T)[0])))
    return np.array(t_cm), np.array(r_deg)


def score(scene: str, algorithm: str, tmp_path: Path) -> tuple[dict, Path, Path]:
    """Summary of a published estimate file against the SfM pGT; DSAC*'s 2 extra columns cut off first."""
    gt_file = PGT / "pgt" / "sfm" / "7scenes" / f"{scene}_test.txt"
    estimates_file = PGT / "estimates" / "sfm" / "7scenes" / f"{scene}_{algorithm}.txt"
    if algorithm.startswith("dsac"):
        cut = tmp_path / estimates_file.name
        cut.write_text("".join(" ".join(line.split()[:8]) + "\n" for line in estimates_file.open()))
        estimates_file = cut
    errors = metrics.compute_errors(readers.read_pgt(gt_file), readers.read_results(estimates_file))
    return metrics.summarize(errors), gt_file, estimates_file


@needs_pgt
@pytest.mark.parametrize(
    ("scene", "algorithm", "recall_5cm5deg"),
    [("chess", "hloc", 1.000), ("stairs", "hloc", 0.720), ("stairs", "dsac_rgb", 0.920)],
)
def test_published_estimates_reproduce_the_reference_recall(tmp_path, scene, algorithm, recall_5cm5deg):
    summary, gt_file, estimates_file = score(scene, algorithm, tmp_path)
    assert summary["num_queries"] == summary["num_localized"] == {"chess": 2000, "stairs": 1000}[scene]
    assert summary["num_unmatched"] == 0
    # The reference evaluator's published output (all test images): fractions of 1000 or 2000 images, exact.
    assert summary["recall"]["5cm5deg"] == pytest.approx(recall_5cm5deg, abs=1e-9)
    t_cm, r_deg = oracle_errors(gt_file, estimates_file)
    assert np.mean(np.maximum(t_cm, r_deg) < 5) == pytest.approx(recall_5cm5deg, abs=1e-9)
    assert summary["median_t_cm"] == pytest.approx(np.median(t_cm), rel=1e-9)
    assert summary["median_r_deg"] == pytest.approx(np.median(r_deg), rel=1e-6)
    for key, (t_max, r_max) in {"2cm2deg": (2, 2), "25cm2deg": (25, 2), "500cm10deg": (500, 10)}.items():
        assert summary["recall"][key] == pytest.approx(np.mean((t_cm < t_max) & (r_deg < r_max)), abs=1e-9)


@needs_pgt
def test_missing_estimates_count_as_failures(tmp_path):
    summary, gt_file, estimates_file = score("fire", "as", tmp_path)  # Active Search left out 1 of 2000
    assert summary["num_queries"] == 2000 and summary["num_localized"] == 1999
    t_cm, r_deg = oracle_errors(gt_file, estimates_file)
    assert np.isinf(t_cm).sum() == 1
    assert summary["median_t_cm"] == pytest.approx(np.median(t_cm), rel=1e-9)
    assert summary["recall"]["5cm5deg"] == pytest.approx(np.mean(np.maximum(t_cm, r_deg) < 5), abs=1e-9)


def test_rotation_error_of_slightly_non_orthonormal_poses_is_not_clipped_to_zero():
    """A 0.5 deg rotation stored with a 2e-4 scale error (as 7Scenes pose.txt files are) keeps its 0.5 deg."""
    from gsff_plugin.eval.metrics import rotation_errors_deg

    angle = np.radians(0.5)
    r_est = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    r_gt = np.eye(3) * (1 + 2e-4)
    error = rotation_errors_deg(r_gt[None], r_est[None])[0]
    assert abs(error - 0.5) < 1e-6


def test_sign_test_is_the_binomial_tail_of_a_fair_coin():
    from gsff_plugin.eval.paired import sign_test

    # closed forms: 5 : 0 -> 2 * 1/32; 9 : 4 (n 13) -> 2 * (1 + 13 + 78 + 286 + 715) / 8192
    assert sign_test(5, 0) == pytest.approx(2 / 32)
    assert sign_test(4, 9) == pytest.approx(2 * 1093 / 8192)
    assert sign_test(6, 6) == 1.0 and sign_test(0, 0) == 1.0
    # a Monte-Carlo fair coin over 55 queries: the share of splits at least as uneven as 38 : 17
    flips = np.random.default_rng(0).integers(0, 2, size=(200_000, 55)).sum(axis=1)
    share = np.mean(np.minimum(flips, 55 - flips) <= 17)
    assert sign_test(38, 17) == pytest.approx(share, abs=0.002) and sign_test(38, 17) < 0.01


def test_paired_comparison_counts_a_failed_query_as_a_loss_and_leaves_ties_out():
    from gsff_plugin.eval.paired import compare_paired

    a = np.array([1.0, 2.0, 4.0, np.inf, 3.0])
    b = np.array([0.5, 2.0, 8.0, 1.0, np.inf])
    result = compare_paired(a, b)
    assert (result.wins, result.losses) == (2, 2)  # 0.5 < 1 and 1 < inf; 8 > 4 and inf > 3; 2 = 2 is a tie
    assert result.p_value == 1.0
    assert result.median_log_ratio == pytest.approx(np.median(np.log([0.5, 1.0, 2.0])))
    with pytest.raises(ValueError, match="one error per query"):
        compare_paired(a, b[:3])
