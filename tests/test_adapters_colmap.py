"""COLMAP adapter and image loader: views from real models, undistortion, writing models, bad input."""

import struct
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch
from gsff_plugin.adapters import (
    load_image,
    load_views,
    read_reconstruction,
    read_rgb,
    views_from_reconstruction,
    write_colmap_model,
)
from gsff_plugin.adapters.images import undistortion_maps
from shared_data import LUND, SNOWMIKU, SNOWMIKU_COLMAP, needs_lund, needs_snowmiku

from gsff_plugin.errors import InputFileError, NameMismatchError, OutputExistsError, UnsupportedCameraError
from gsff_plugin.views import View


def quaternion_matrix(qw, qx, qy, qz) -> np.ndarray:
    """Textbook unit-quaternion rotation (w, x, y, z)."""
    return np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)],
            [2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)],
            [2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )


def read_images_txt(path: Path) -> dict[str, np.ndarray]:
    """Poses of a COLMAP images.txt parsed by hand (every other line: 'ID QW QX QY QZ TX TY TZ CAM NAME')."""
    lines = [line for line in path.read_text().splitlines() if not line.startswith("#")]
    poses = {}
    for line in lines[::2]:
        fields = line.split()
        pose = np.eye(4)
        pose[:3, :3] = quaternion_matrix(*map(float, fields[1:5]))
        pose[:3, 3] = list(map(float, fields[5:8]))
        poses[fields[9]] = pose
    return poses


@needs_lund
def test_lund_door_text_model():
    views = load_views(LUND / "colmap_ground_truth", LUND / "images")
    expected = read_images_txt(LUND / "colmap_ground_truth" / "images.txt")
    assert [v.name for v in views] == sorted(expected) and len(views) == 12
    f, cx, cy, k = 2435.38, 648.0, 968.0, -0.0336422  # cameras.txt: SIMPLE_RADIAL 1296 1936
    for view in views:
        assert (view.width, view.height, view.source_size) == (428, 640, (1296, 1936))
        sx, sy = 428 / 1296, 640 / 1936
        assert np.allclose(view.K, [[f * sx, 0, cx * sx], [0, f * sy, cy * sy], [0, 0, 1]], rtol=1e-12)
        assert view.distortion == (k, 0.0, 0.0, 0.0)
        assert np.allclose(view.cam_from_world, expected[view.name], atol=1e-6)
        assert view.image_path == LUND / "images" / view.name
    image = load_image(views[0])
    assert image.shape == (3, 640, 428) and image.dtype == torch.float32
    assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0 and float(image.std()) > 0.05


@needs_snowmiku
def test_snowmiku_binary_pinhole_model():
    reconstruction = pycolmap.Reconstruction(str(SNOWMIKU_COLMAP / "sparse"))
    views = load_views(SNOWMIKU_COLMAP / "sparse", SNOWMIKU_COLMAP / "images")
    assert len(views) == 97 and [v.name for v in views] == sorted(v.name for v in views)
    for view in views:
        image = reconstruction.find_image_with_name(view.name)
        assert np.array_equal(view.cam_from_world[:3], image.cam_from_world().matrix())
        assert np.array_equal(view.K, reconstruction.cameras[image.camera_id].calibration_matrix())
        assert (view.width, view.height, view.distortion) == (640, 480, ())
    half = load_views(
        SNOWMIKU_COLMAP / "sparse",
        SNOWMIKU_COLMAP / "images",
        max_size=320,
        names=[views[5].name, views[2].name],
    )
    assert [v.name for v in half] == [views[2].name, views[5].name]
    assert (half[0].width, half[0].height) == (320, 240) and np.allclose(half[0].K[:2], views[2].K[:2] / 2)
    # a pinhole view at the file's own size: the decoded file, untouched
    raw = cv2.cvtColor(cv2.imread(str(views[0].image_path)), cv2.COLOR_BGR2RGB)
    assert torch.equal(load_image(views[0]), torch.from_numpy(raw).permute(2, 0, 1).float() / 255)
    with pytest.raises(NameMismatchError, match=r"1 requested images are not registered.*'nope.jpg'"):
        load_views(SNOWMIKU_COLMAP / "sparse", SNOWMIKU_COLMAP / "images", names=["nope.jpg", views[0].name])


def test_folder_without_model(tmp_path):
    with pytest.raises(InputFileError, match=r"no COLMAP model here \(no images.bin or images.txt\)"):
        load_views(tmp_path, tmp_path)
    (tmp_path / "sparse" / "0").mkdir(parents=True)
    (tmp_path / "sparse" / "0" / "images.bin").write_bytes(b"")
    with pytest.raises(InputFileError, match=r"no COLMAP model here.*e\.g\. .*sparse/0"):
        load_views(tmp_path, tmp_path)


@needs_lund
def test_missing_images_one_error_listing_them(tmp_path):
    with pytest.raises(InputFileError) as info:
        load_views(LUND / "colmap_ground_truth", tmp_path)
    message = str(info.value)
    assert "12 of 12 images" in message and "DSC_0001.JPG" in message and "DSC_0010.JPG" in message
    assert "DSC_0011.JPG" not in message and "and 2 more" in message


def single_camera_model(folder: Path, camera: pycolmap.Camera, names: list[str]) -> None:
    camera.camera_id = 1
    reconstruction = pycolmap.Reconstruction()
    reconstruction.add_camera_with_trivial_rig(camera)
    for image_id, name in enumerate(names, start=1):
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    folder.mkdir(parents=True, exist_ok=True)
    reconstruction.write(str(folder))


def test_unsupported_camera_model(tmp_path):
    camera = pycolmap.Camera(
        model="OPENCV_FISHEYE", width=64, height=48, params=[40, 40, 32, 24, 0.1, 0, 0, 0]
    )
    single_camera_model(tmp_path / "model", camera, ["a.png"])
    with pytest.raises(UnsupportedCameraError, match=r"OPENCV_FISHEYE is not supported.*image_undistorter"):
        load_views(tmp_path / "model", tmp_path)


def closed_form_distort(view: View, xy: np.ndarray) -> np.ndarray:
    """COLMAP pixel of undistorted COLMAP pixels ``xy`` through the OpenCV model (closed form, float64)."""
    K = view.K
    k1, k2, p1, p2 = view.distortion
    u, v = (xy[:, 0] - K[0, 2]) / K[0, 0], (xy[:, 1] - K[1, 2]) / K[1, 1]
    r2 = u * u + v * v
    radial = 1 + k1 * r2 + k2 * r2 * r2
    ud = u * radial + 2 * p1 * u * v + p2 * (r2 + 2 * u * u)
    vd = v * radial + 2 * p2 * u * v + p1 * (r2 + 2 * v * v)
    return np.stack([K[0, 0] * ud + K[0, 2], K[1, 1] * vd + K[1, 2]], axis=1)


def map_positions(view: View, pixels: np.ndarray) -> np.ndarray:
    """Where the undistortion maps send the centres of integer ``pixels`` (x, y), in COLMAP coordinates."""
    map_x, map_y = undistortion_maps(view)
    x, y = pixels[:, 0], pixels[:, 1]
    return np.stack([map_x[y, x], map_y[y, x]], axis=1).astype(np.float64) + 0.5


def test_undistortion_maps_follow_the_closed_form_models(tmp_path):
    cameras = {
        "SIMPLE_RADIAL": [3276.92, 2016.0, 1512.0, 0.03212],
        "RADIAL": [3000.0, 2000.0, 1500.0, -0.05, 0.01],
        "OPENCV": [3100.0, 3050.0, 2010.0, 1520.0, -0.04, 0.008, 0.001, -0.0007],
    }
    rng = np.random.default_rng(0)
    for model, params in cameras.items():
        folder = tmp_path / model
        single_camera_model(
            folder, pycolmap.Camera(model=model, width=4032, height=3024, params=params), ["a.jpg"]
        )
        reconstruction = read_reconstruction(folder)
        camera = reconstruction.cameras[1]
        for max_size in (640, 333):
            (view,) = views_from_reconstruction(reconstruction, tmp_path, max_size)
            pixels = np.stack([rng.integers(0, view.width, 500), rng.integers(0, view.height, 500)], axis=1)
            pixels = np.concatenate([pixels, [[0, 0], [view.width - 1, view.height - 1]]])
            centres = pixels + 0.5
            got = map_positions(view, pixels)
            assert np.abs(got - closed_form_distort(view, centres)).max() < 2e-3, (model, max_size)
            # a second oracle: pycolmap's camera model at the source resolution, scaled per axis
            scale = np.array([view.width / camera.width, view.height / camera.height])
            focal = np.array([camera.focal_length_x, camera.focal_length_y])
            principal = np.array([camera.principal_point_x, camera.principal_point_y])
            rays = np.concatenate([(centres / scale - principal) / focal, np.ones((len(centres), 1))], axis=1)
            assert np.abs(got - camera.img_from_cam(rays) * scale).max() < 2e-3, (model, max_size)


def snowmiku_camera() -> pycolmap.Camera:
    """The original SIMPLE_RADIAL camera, read from distorted_sparse_0/cameras.bin by hand (one camera)."""
    data = (SNOWMIKU / "distorted_sparse_0" / "cameras.bin").read_bytes()
    (count,), (_, model_id, width, height) = (
        struct.unpack_from("<Q", data),
        struct.unpack_from("<iiQQ", data, 8),
    )
    assert count == 1 and model_id == 2  # SIMPLE_RADIAL
    return pycolmap.Camera(
        model="SIMPLE_RADIAL", width=width, height=height, params=list(struct.unpack_from("<4d", data, 32))
    )


@needs_snowmiku
@pytest.mark.parametrize("max_size", [640, 320])
def test_snowmiku_undistortion_matches_the_undistorted_photos(tmp_path, max_size):
    """input_640x480 holds the SIMPLE_RADIAL photos (camera 4032x3024 scaled by 640/4032);
    snowmiku_colmap/images holds them undistorted to the pinhole with the same f and c: ours must match."""
    names = sorted(p.name for p in (SNOWMIKU / "input_640x480").iterdir())[::20]
    camera = snowmiku_camera()
    assert (camera.width, camera.height) == (4032, 3024) and abs(camera.params[3] - 0.03212) < 1e-5
    single_camera_model(tmp_path / "model", camera, names)
    views = load_views(tmp_path / "model", SNOWMIKU / "input_640x480", max_size=max_size)
    for view in views:
        size = (view.width, view.height)
        assert size == (max_size, max_size * 3 // 4) and view.distortion == (camera.params[3], 0.0, 0.0, 0.0)
        assert np.allclose(view.K[0, 0], camera.params[0] * max_size / 4032)
        undistorted = load_image(view).numpy()
        reference = cv2.resize(
            read_rgb(SNOWMIKU_COLMAP / "images" / view.name), size, interpolation=cv2.INTER_AREA
        )
        raw = cv2.resize(read_rgb(view.image_path), size, interpolation=cv2.INTER_AREA)
        inner = (slice(None), slice(8, -8), slice(8, -8))
        error = np.abs(undistorted - reference.transpose(2, 0, 1) / 255.0)[inner].mean()
        error_raw = np.abs(raw.transpose(2, 0, 1) / 255.0 - reference.transpose(2, 0, 1) / 255.0)[
            inner
        ].mean()
        assert error < 0.006 and error < 0.5 * error_raw, (view.name, error, error_raw)


@needs_snowmiku
def test_image_with_another_aspect_ratio(tmp_path):
    camera = pycolmap.Camera(model="PINHOLE", width=480, height=640, params=[500, 500, 240, 320])
    name = sorted(p.name for p in (SNOWMIKU_COLMAP / "images").iterdir())[0]
    single_camera_model(tmp_path / "model", camera, [name])
    (view,) = load_views(tmp_path / "model", SNOWMIKU_COLMAP / "images")
    with pytest.raises(InputFileError, match=r"image is 640x480 but its camera is 480x640.*EXIF"):
        load_image(view)


@needs_snowmiku
def test_write_colmap_model_round_trip(tmp_path):
    views = load_views(SNOWMIKU_COLMAP / "sparse", SNOWMIKU_COLMAP / "images", max_size=320)[:7]
    rng = np.random.default_rng(1)
    xyz, rgb = rng.normal(size=(50, 3)), rng.integers(0, 256, (50, 3), dtype=np.uint8)
    write_colmap_model(tmp_path / "model", views, xyz, rgb)
    reconstruction = pycolmap.Reconstruction(str(tmp_path / "model"))
    assert reconstruction.num_cameras() == 1 and reconstruction.cameras[1].model_name == "PINHOLE"
    points = sorted(reconstruction.points3D.values(), key=lambda p: p.xyz[0])
    order = np.argsort(xyz[:, 0])
    assert np.array_equal(np.array([p.xyz for p in points]), xyz[order])
    assert np.array_equal(np.array([p.color for p in points]), rgb[order])
    back = load_views(tmp_path / "model", SNOWMIKU_COLMAP / "images", max_size=320)
    assert [v.name for v in back] == [v.name for v in views]
    for a, b in zip(back, views, strict=True):
        assert np.allclose(a.K, b.K, rtol=1e-15) and (a.width, a.height) == (b.width, b.height)
        assert np.allclose(a.cam_from_world, b.cam_from_world, atol=1e-12)
    with pytest.raises(OutputExistsError):
        write_colmap_model(tmp_path / "model", views[:2])
    write_colmap_model(tmp_path / "model", views[:2], overwrite=True)
    assert pycolmap.Reconstruction(str(tmp_path / "model")).num_images() == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model"]


def test_write_colmap_model_shares_equal_cameras(tmp_path):
    K = np.array([[100.0, 0, 32], [0, 100, 24], [0, 0, 1]])
    other = K.copy()
    other[0, 0] = 120.0
    views = [
        View(f"im{i}.png", tmp_path / f"im{i}.png", k, np.eye(4), 64, 48) for i, k in enumerate([K, K, other])
    ]
    write_colmap_model(tmp_path / "model", views)
    reconstruction = pycolmap.Reconstruction(str(tmp_path / "model"))
    assert reconstruction.num_cameras() == 2 and reconstruction.num_points3D() == 0
    cameras = [reconstruction.cameras[reconstruction.find_image_with_name(v.name).camera_id] for v in views]
    assert [c.params[0] for c in cameras] == [100.0, 100.0, 120.0]


@pytest.fixture
def snowmiku_model(tmp_path):
    """A copy of the snowmiku binary model (97 images, 25,784 points3D) to damage."""
    import shutil

    if not SNOWMIKU_COLMAP.is_dir():
        pytest.skip(f"{SNOWMIKU_COLMAP} is absent")
    shutil.copytree(SNOWMIKU_COLMAP / "sparse", tmp_path / "sparse")
    return tmp_path / "sparse"


def _damage(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "empty":
        data = bytearray()
    elif how == "cut":
        data = data[: len(data) - 10]
    elif how == "half":
        data = data[: len(data) // 2]
    elif how == "huge_count":
        data[:8] = struct.pack("<Q", 1 << 40)
    elif how == "huge_track":  # the first point's track length (after id, xyz, rgb, error)
        data[8 + 43 : 8 + 51] = struct.pack("<Q", 1 << 50)
    elif how == "trailing":
        data += b"\0" * 5
    path.write_bytes(bytes(data))


@pytest.mark.parametrize(
    "name, how, match",
    [
        ("points3D.bin", "empty", "0 bytes, too short"),
        ("points3D.bin", "cut", "announces 25784 points3D, but record 25783"),
        ("points3D.bin", "huge_count", "announces 1099511627776 points3D, but record 25784"),
        ("points3D.bin", "huge_track", "record 0 .point with a track of 1125899906842624 elements"),
        ("images.bin", "half", "announces 97 images"),
        ("images.bin", "trailing", "5 bytes after the 97 images"),
        ("cameras.bin", "half", "announces 1 cameras, but record 0"),
        ("cameras.bin", "empty", "0 bytes"),
    ],
)
def test_corrupt_binary_model_files_are_named_before_pycolmap_reads_them(snowmiku_model, name, how, match):
    _damage(snowmiku_model / name, how)
    with pytest.raises(InputFileError, match=rf"{name}: .*{match}") as error:
        read_reconstruction(snowmiku_model)
    assert "undistort" not in str(error.value)


@needs_snowmiku
def test_binary_model_record_counts_match_pycolmap():
    from gsff_plugin.adapters.colmap_files import check_binary_file

    reconstruction = pycolmap.Reconstruction(str(SNOWMIKU_COLMAP / "sparse"))
    counts = [check_binary_file(SNOWMIKU_COLMAP / "sparse" / f) for f in ("cameras.bin", "images.bin", "points3D.bin")]
    assert counts == [reconstruction.num_cameras(), reconstruction.num_images(), reconstruction.num_points3D()]


def test_two_registered_images_of_one_name_are_named_as_duplicates(tmp_path):
    # before: "1 images of the COLMAP model have no pose and are skipped", and a map of the other views
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    pose = np.eye(4)
    views = [View(name=name, image_path=tmp_path / name, K=K, cam_from_world=pose, width=64, height=48)
             for name in ("a.png", "a.png", "c.png")]
    write_colmap_model(tmp_path / "model", views)
    with pytest.raises(NameMismatchError, match=r"1 image names stand more than once among the registered images "
                                                r"of the COLMAP model, e\.g\. \['a\.png'\]"):
        views_from_reconstruction(read_reconstruction(tmp_path / "model"), tmp_path)
    write_colmap_model(tmp_path / "model", views[1:], overwrite=True)
    assert [v.name for v in views_from_reconstruction(read_reconstruction(tmp_path / "model"), tmp_path)] == [
        "a.png", "c.png"]
