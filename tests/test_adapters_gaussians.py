"""3DGS file adapters: Inria PLY, gsplat checkpoints, nerfstudio exports, load_gaussians and bad input."""

import json
import math
import re
from pathlib import Path

import numpy as np
import plyfile
import pytest
import torch
from gsff_plugin.adapters import load_gaussians, read_ply, write_ply
from gsff_plugin.adapters.ply import NERFSTUDIO_COMMENT
from shared_data import DATA

from gsff_plugin.errors import InputFileError, InvalidGaussiansError
from gsff_plugin.gaussians import Gaussians, matrix_to_quaternion

FIXTURE = DATA / "fixtures" / "inria_3dgs_9k.ply"
needs_fixture = pytest.mark.skipif(not FIXTURE.is_file(), reason=f"{FIXTURE} is absent")
FIELDS = ("means", "quats", "log_scales", "opacity_logits", "sh")


def random_gaussians(n: int, sh_size: int, seed: int = 0) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(n, 3, generator=g),
        quats=torch.randn(n, 4, generator=g),
        log_scales=torch.randn(n, 3, generator=g) - 3,
        opacity_logits=torch.randn(n, generator=g),
        sh=torch.randn(n, sh_size, 3, generator=g),
    )


def assert_bitwise_equal(a: Gaussians, b: Gaussians) -> None:
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype == torch.float32 and x.shape == y.shape, name
        assert torch.equal(x.view(torch.int32), y.view(torch.int32)), name


def raw_vertex_table(path: Path) -> tuple[list[str], np.ndarray]:
    """Oracle independent of plyfile: parse the header by hand, read the float32 body with numpy."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[1] == "format binary_little_endian 1.0"
    names = [line.split()[2] for line in header if line.startswith("property float ")]
    count = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
    return names, np.frombuffer(data[end:], dtype="<f4").reshape(count, len(names))


@needs_fixture
def test_inria_fixture_fields_match_a_hand_parser():
    gaussians = read_ply(FIXTURE)
    names, table = raw_vertex_table(FIXTURE)
    col = {name: table[:, i] for i, name in enumerate(names)}
    assert len(gaussians) == 9080 and gaussians.sh_degree == 3 and gaussians.sh.shape == (9080, 16, 3)
    assert np.array_equal(gaussians.means.numpy(), np.stack([col["x"], col["y"], col["z"]], 1))
    assert np.array_equal(gaussians.quats.numpy(), np.stack([col[f"rot_{i}"] for i in range(4)], 1))
    assert np.array_equal(gaussians.log_scales.numpy(), np.stack([col[f"scale_{i}"] for i in range(3)], 1))
    assert np.array_equal(gaussians.opacity_logits.numpy(), col["opacity"])
    for c in range(3):
        assert np.array_equal(gaussians.sh[:, 0, c].numpy(), col[f"f_dc_{c}"])
        for k in range(1, 16):  # channel-major: f_rest index = c * (K - 1) + (k - 1)
            assert np.array_equal(gaussians.sh[:, k, c].numpy(), col[f"f_rest_{c * 15 + k - 1}"])


@needs_fixture
def test_inria_fixture_round_trip_is_bitwise(tmp_path):
    original = load_gaussians(FIXTURE)
    write_ply(tmp_path / "copy.ply", original)
    assert_bitwise_equal(original, load_gaussians(tmp_path / "copy.ply"))
    # The fixture has zero normals, as Inria writes: the whole file comes back byte for byte.
    assert (tmp_path / "copy.ply").read_bytes() == FIXTURE.read_bytes()
    assert [p.name for p in tmp_path.iterdir()] == ["copy.ply"]


@pytest.mark.parametrize("sh_size", [1, 4, 9, 16])
def test_every_sh_degree_round_trips_and_extra_fields_are_ignored(tmp_path, sh_size):
    gaussians = random_gaussians(37, sh_size)
    write_ply(tmp_path / "g.ply", gaussians)
    assert_bitwise_equal(gaussians, read_ply(tmp_path / "g.ply"))
    # add STDLoc-style loc_* fields and put the columns in another order: still the same Gaussians
    vertex = plyfile.PlyData.read(str(tmp_path / "g.ply"))["vertex"].data
    names = list(vertex.dtype.names)[::-1]
    extra = np.empty(len(vertex), dtype=[(n, "<f4") for n in names] + [("loc_0", "<f4"), ("loc_1", "<f4")])
    for n in names:
        extra[n] = vertex[n]
    extra["loc_0"], extra["loc_1"] = 1.0, 2.0
    plyfile.PlyData([plyfile.PlyElement.describe(extra, "vertex")]).write(str(tmp_path / "extra.ply"))
    assert_bitwise_equal(gaussians, load_gaussians(tmp_path / "extra.ply"))


def test_big_endian_and_double_ply(tmp_path):
    gaussians = random_gaussians(11, 4)
    write_ply(tmp_path / "g.ply", gaussians)
    vertex = plyfile.PlyData.read(str(tmp_path / "g.ply"))["vertex"].data
    element = plyfile.PlyElement.describe(vertex, "vertex")
    plyfile.PlyData([element], byte_order=">").write(str(tmp_path / "be.ply"))
    assert_bitwise_equal(gaussians, load_gaussians(tmp_path / "be.ply"))
    doubles = vertex.astype([(name, "<f8") for name in vertex.dtype.names])
    plyfile.PlyData([plyfile.PlyElement.describe(doubles, "vertex")]).write(str(tmp_path / "f8.ply"))
    assert_bitwise_equal(gaussians, load_gaussians(tmp_path / "f8.ply"))


def test_write_ply_failure_leaves_the_old_file(tmp_path, monkeypatch):
    target = tmp_path / "g.ply"
    write_ply(target, random_gaussians(5, 1))
    before = target.read_bytes()

    def fail(self, stream):
        Path(stream).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(plyfile.PlyData, "write", fail)
    with pytest.raises(OSError, match="disk full"):
        write_ply(target, random_gaussians(9, 1))
    assert target.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["g.ply"]


def splats_of(gaussians: Gaussians) -> dict:
    return {
        "means": gaussians.means, "quats": gaussians.quats, "scales": gaussians.log_scales,
        "opacities": gaussians.opacity_logits, "sh0": gaussians.sh[:, :1], "shN": gaussians.sh[:, 1:],
    }


@pytest.mark.parametrize("layout", ["checkpoint", "splats-only", "legacy-pickle"])
def test_gsplat_checkpoint(tmp_path, layout):
    gaussians = random_gaussians(21, 9)
    splats = {name: torch.nn.Parameter(value.clone()) for name, value in splats_of(gaussians).items()}
    if layout == "splats-only":
        torch.save(splats, tmp_path / "ckpt.pt")
    else:
        torch.save({"step": 29999, "splats": splats}, tmp_path / "ckpt.pt",
                   _use_new_zipfile_serialization=layout == "checkpoint")
    assert_bitwise_equal(gaussians, load_gaussians(tmp_path / "ckpt.pt"))
    assert_bitwise_equal(gaussians, load_gaussians(tmp_path / "ckpt.pt", format="gsplat"))


def test_gsplat_degree_zero_without_shn(tmp_path):
    gaussians = random_gaussians(4, 1)
    splats = splats_of(gaussians)
    del splats["shN"]
    torch.save({"splats": splats}, tmp_path / "ckpt.pt")
    assert_bitwise_equal(gaussians, load_gaussians(tmp_path / "ckpt.pt"))


def test_gsplat_bad_checkpoints(tmp_path):
    splats = splats_of(random_gaussians(4, 4))
    del splats["sh0"]
    torch.save({"splats": splats}, tmp_path / "missing.pt")
    with pytest.raises(InputFileError, match=r"missing.pt: gsplat splats lack the tensors \['sh0'\]"):
        load_gaussians(tmp_path / "missing.pt")
    torch.save({"splats": splats_of(random_gaussians(4, 4)), "cfg": Path("x")}, tmp_path / "objects.pt")
    with pytest.raises(InputFileError, match=r"objects.pt: cannot load as a torch checkpoint.*gsplat"):
        load_gaussians(tmp_path / "objects.pt")
    torch.save({"splats": splats_of(random_gaussians(400, 4))}, tmp_path / "full.pt")
    data = (tmp_path / "full.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputFileError, match=r"cut.pt: cannot load as a torch checkpoint.*truncated"):
        load_gaussians(tmp_path / "cut.pt")


def rotation_about(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def nerfstudio_export(gaussians: Gaussians, rotation, translation, scale) -> Gaussians:
    """What nerfstudio would hold: x_ns = s (R x + t), R_ns = R R_g, scales * s (numpy/float64 oracle)."""
    means = scale * (gaussians.means.double().numpy() @ rotation.T + translation)
    rotations = rotation @ gaussians.rotations.double().numpy()
    return Gaussians(
        means=torch.from_numpy(means).float(),
        quats=matrix_to_quaternion(torch.from_numpy(rotations)).float(),
        log_scales=gaussians.log_scales + math.log(scale),
        opacity_logits=gaussians.opacity_logits,
        sh=gaussians.sh,
    )


def write_transforms(path: Path, rotation, translation, scale) -> None:
    matrix = np.hstack([rotation, translation[:, None]])
    path.write_text(json.dumps({"transform": matrix.tolist(), "scale": scale}))


@needs_fixture
def test_nerfstudio_export_maps_back_to_the_colmap_frame(tmp_path):
    original = load_gaussians(FIXTURE)
    rotation = rotation_about([0.3, -1.0, 0.5], 2.1)
    translation, scale = np.array([0.4, -1.3, 2.2]), 0.137
    write_ply(tmp_path / "splat.ply", nerfstudio_export(original, rotation, translation, scale))
    write_transforms(tmp_path / "dataparser_transforms.json", rotation, translation, scale)
    loaded = load_gaussians(tmp_path / "splat.ply")  # auto: the json beside the PLY
    extent = float((original.means.amax(0) - original.means.amin(0)).norm())
    assert float((loaded.means - original.means).abs().max()) < 1e-5 * extent
    cov_in, cov_out = original.covariances.double(), loaded.covariances.double()
    size = cov_in.diagonal(dim1=1, dim2=2).sum(1)[:, None, None]
    assert float(((cov_out - cov_in).abs() / size).max()) < 1e-5
    assert torch.equal(loaded.opacity_logits, original.opacity_logits) and torch.equal(loaded.sh, original.sh)
    # the same, with the json elsewhere given explicitly and the format named
    elsewhere = tmp_path / "outputs" / "dataparser_transforms.json"
    elsewhere.parent.mkdir()
    (tmp_path / "dataparser_transforms.json").rename(elsewhere)
    again = load_gaussians(tmp_path / "splat.ply", format="nerfstudio", transforms=elsewhere)
    assert torch.equal(again.means, loaded.means)
    # the PLY read as Inria is the normalised one: far from the original
    assert float((load_gaussians(tmp_path / "splat.ply").means - original.means).abs().max()) > 0.1 * extent


def test_nerfstudio_without_transforms_says_so(tmp_path):
    gaussians = random_gaussians(6, 1)
    write_ply(tmp_path / "plain.ply", gaussians)
    with pytest.raises(InputFileError, match=r"plain.ply: a nerfstudio export.*normalised frame.*"
                                             r"dataparser_transforms.json.*splatfacto"):
        load_gaussians(tmp_path / "plain.ply", format="nerfstudio")
    vertex = plyfile.PlyData.read(str(tmp_path / "plain.ply"))["vertex"]
    plyfile.PlyData([vertex], comments=[f"{NERFSTUDIO_COMMENT} 1.1.5", "Vertical Axis: z"]).write(
        str(tmp_path / "splat.ply"))
    with pytest.raises(InputFileError, match=r"splat.ply: a nerfstudio export.*normalised frame"):
        load_gaussians(tmp_path / "splat.ply")
    assert_bitwise_equal(gaussians, load_gaussians(tmp_path / "splat.ply", format="inria"))


def test_bad_dataparser_transforms(tmp_path):
    write_ply(tmp_path / "splat.ply", random_gaussians(3, 1))
    json_path = tmp_path / "dataparser_transforms.json"
    json_path.write_text('{"transform": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]], "scale": 1.0}')
    with pytest.raises(InputFileError, match=r"transforms.json: 'transform'\[:3, :3\] is not a rotation"):
        load_gaussians(tmp_path / "splat.ply")
    json_path.write_text('{"transform": [[1, 0, 0, 0]]}')
    with pytest.raises(InputFileError, match=r"dataparser_transforms.json: cannot read.*\"scale\""):
        load_gaussians(tmp_path / "splat.ply")


@needs_fixture
def test_truncated_ply(tmp_path):
    data = FIXTURE.read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputFileError, match=r"cut.ply: truncated or corrupt PLY file .*early end-of-file"):
        load_gaussians(tmp_path / "cut.ply")
    (tmp_path / "header.ply").write_bytes(data[:300])
    with pytest.raises(InputFileError, match=r"header.ply: truncated or corrupt PLY"):
        load_gaussians(tmp_path / "header.ply")


def test_nan_in_a_field_names_path_field_and_count(tmp_path):
    gaussians = random_gaussians(30, 4)
    gaussians.opacity_logits[[1, 4, 8, 9]] = float("nan")
    write_ply(tmp_path / "nan.ply", gaussians)
    path = str(tmp_path / "nan.ply")
    with pytest.raises(InvalidGaussiansError) as info:
        load_gaussians(path)
    assert str(info.value).startswith(path) and "'opacity_logits'" in str(info.value)
    assert "in 4 of 30 rows" in str(info.value)


def test_unknown_empty_missing_and_mismatched_files(tmp_path):
    (tmp_path / "points.txt").write_text("1 2 3\n")
    with pytest.raises(InputFileError, match=r"points.txt: a file starting with .* unknown format; expected"):
        load_gaussians(tmp_path / "points.txt")
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(InputFileError, match=r"empty.ply: an empty file"):
        load_gaussians(tmp_path / "empty.ply")
    with pytest.raises(InputFileError, match=re.escape(f"{tmp_path / 'nope.ply'}: no such file")):
        load_gaussians(tmp_path / "nope.ply")
    write_ply(tmp_path / "g.ply", random_gaussians(3, 1))
    with pytest.raises(InputFileError, match=r"g.ply: a ply file, but format='gsplat' expects a torch file"):
        load_gaussians(tmp_path / "g.ply", format="gsplat")
    cloud = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
    plyfile.PlyData([plyfile.PlyElement.describe(cloud, "vertex")]).write(str(tmp_path / "cloud.ply"))
    with pytest.raises(InputFileError, match=r"cloud.ply: PLY vertex element lacks the 3DGS properties"):
        load_gaussians(tmp_path / "cloud.ply")


def test_a_ply_with_no_vertices_is_an_input_error(tmp_path):
    write_ply(tmp_path / "none.ply", random_gaussians(0, 1))
    with pytest.raises(InputFileError, match=r"none.ply: the PLY holds 0 vertices"):
        load_gaussians(tmp_path / "none.ply")


@pytest.mark.parametrize("text", [False, True])
def test_a_header_that_under_counts_its_vertices_is_an_input_error(tmp_path, text):
    gaussians = random_gaussians(10, 1)
    write_ply(tmp_path / "full.ply", gaussians)
    vertex = plyfile.PlyData.read(str(tmp_path / "full.ply"))["vertex"]
    plyfile.PlyData([vertex], text=text).write(str(tmp_path / "g.ply"))
    assert len(load_gaussians(tmp_path / "g.ply")) == 10  # the complete file reads
    data = (tmp_path / "g.ply").read_bytes()
    (tmp_path / "g.ply").write_bytes(data.replace(b"element vertex 10\n", b"element vertex 7\n", 1))
    unit = "3 lines" if text else f"{3 * 4 * len(vertex.properties)} bytes, about 3 more rows"
    with pytest.raises(InputFileError, match=rf"g.ply: {unit} of data after the 7 vertex its header declares"):
        load_gaussians(tmp_path / "g.ply")
