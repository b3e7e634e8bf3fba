"""Frame check on real data: aligned Gaussians pass, the same Gaussians in a nerfstudio-like frame warn."""

import logging
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import torch
from gsff_plugin.adapters import check_alignment, load_gaussians, load_views, similarity_transform
from gsff_plugin.adapters.alignment import visible_mask
from shared_data import SNOWMIKU_COLMAP as SNOWMIKU

from gsff_plugin import logger
from gsff_plugin.gaussians import Gaussians
from gsff_plugin.views import View

needs_snowmiku = pytest.mark.skipif(not SNOWMIKU.is_dir(), reason=f"{SNOWMIKU} is absent")


@pytest.fixture
def warnings(caplog):
    logger.addHandler(caplog.handler)
    caplog.set_level(logging.WARNING, logger="gsff_plugin")
    yield caplog
    logger.removeHandler(caplog.handler)


def test_visible_mask_hand_case():
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [0, 0, 1]  # camera at z = -1 looking along +z
    means = torch.tensor([[0, 0, 0], [0, 0, -0.9], [0, 0, -2], [1, 0, 0], [-0.49, 0.49, 0]]).double()
    # depth 1 at the centre; depth 0.1 (< 0.2); behind; u = 150 outside; u = 1, v = 99 inside
    assert visible_mask(means, [(K, pose, 100, 100)], 0.2).tolist() == [True, False, False, False, True]


@needs_snowmiku
def test_aligned_real_gaussians_pass(warnings):
    gaussians = load_gaussians(SNOWMIKU / "gaussians_fit.ply")
    reconstruction = pycolmap.Reconstruction(str(SNOWMIKU / "sparse"))
    report = check_alignment(gaussians, reconstruction)
    assert not report.likely_misaligned and not warnings.records
    assert report.point_share > 0.8 and report.visible_share > 0.95
    assert (report.num_gaussians, report.num_points, report.num_cameras) == (25784, 500, 97)
    # views and explicit points give the same answer
    views = load_views(SNOWMIKU / "sparse", SNOWMIKU / "images", max_size=320)
    points = np.array([p.xyz for p in reconstruction.points3D.values()])
    same = check_alignment(gaussians, views, points_xyz=points)
    assert same.point_share == report.point_share and same.visible_share == report.visible_share
    assert check_alignment(gaussians, views).point_share is None


@needs_snowmiku
def test_gaussians_in_a_normalised_frame_warn(warnings):
    gaussians = load_gaussians(SNOWMIKU / "gaussians_fit.ply")
    reconstruction = pycolmap.Reconstruction(str(SNOWMIKU / "sparse"))
    centres = np.array([image.projection_center() for image in reconstruction.images.values()])
    # nerfstudio-like: centre on the cameras, scale them into [-1, 1], rotate
    scale = 1.0 / np.abs(centres - centres.mean(0)).max()
    angle = 0.7
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    moved = similarity_transform(gaussians, scale, rotation, -scale * rotation @ centres.mean(0))
    report = check_alignment(moved, reconstruction)
    assert report.likely_misaligned and report.point_share < 0.05
    assert len(warnings.records) == 1 and "look like different frames" in warnings.records[0].getMessage()
    assert "dataparser_transforms.json" in warnings.records[0].getMessage()


def test_gaussians_behind_the_cameras_warn_without_points(warnings):
    g = torch.Generator().manual_seed(0)
    gaussians = Gaussians(
        means=torch.randn(500, 3, generator=g) * 0.1 + torch.tensor([0.0, 0.0, -5.0]),
        quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(500, 1),
        log_scales=torch.full((500, 3), -3.0),
        opacity_logits=torch.zeros(500),
        sh=torch.zeros(500, 1, 3),
    )
    K = np.array([[100.0, 0, 50], [0, 100, 50], [0, 0, 1]])
    views = [View("a.png", Path("a.png"), K, np.eye(4), 100, 100)]
    report = check_alignment(gaussians, views)
    assert report.point_share is None and report.visible_share == 0.0 and report.likely_misaligned
    assert len(warnings.records) == 1
    flipped = similarity_transform(gaussians, 1.0, np.diag([1.0, -1.0, -1.0]), np.zeros(3))  # now in front
    assert check_alignment(flipped, views).visible_share == 1.0 and len(warnings.records) == 1
