"""The onnxruntime feature backend (``features.onnx``): DISK through ONNX Runtime against the torch reference on
real photos, the keyed export cache, and the fallback to torch where the runtime is missing.

Tolerances (float32 both sides; the runtime's kernels sum in another order): heatmap within 1e-3 of its range
at every pixel, the same keypoints but for 1 %, descriptors (at the keypoints and at every pixel of the dense
map) at a cosine of at least 0.99999 to torch's.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from gsff_plugin import logger
from gsff_plugin.errors import ExtractorError
from gsff_plugin.features import onnx
from gsff_plugin.features.base import Extractor
from gsff_plugin.features.disk import DiskExtractor

pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install -e '.[dev]')")
pytest.importorskip("onnx", reason="onnx is not installed (pip install -e '.[dev]')")

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
PHOTOS = [(DATA / "snowmiku_colmap" / "images" / "20240212_003919.jpg", (640, 480)),
          (DATA / "lund_door" / "images" / "DSC_0001.JPG", (324, 484))]  # the door: sides not multiples of 16
needs_photos = pytest.mark.skipif(not all(path.is_file() for path, _ in PHOTOS),
                                  reason="../shared/data/real (snowmiku_colmap, lund_door) is absent")
HEATMAP_SHARE, KEYPOINT_SHARE, MIN_COSINE = 1e-3, 0.99, 0.99999


def photo(path: Path, size: tuple[int, int]) -> torch.Tensor:
    """(3, H, W) float RGB in [0, 1] of the photo at ``path``, area-resized to ``size`` (W, H)."""
    rgb = cv2.resize(cv2.imread(str(path)), size, interpolation=cv2.INTER_AREA)[:, :, ::-1]
    return torch.from_numpy(rgb.copy()).permute(2, 0, 1).float() / 255.0


class CountedExports:
    """``torch.onnx.export`` wrapped to count its calls."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.calls, self.export = 0, torch.onnx.export
        monkeypatch.setattr(torch.onnx, "export", self)

    def __call__(self, *args, **kwargs):
        self.calls += 1
        return self.export(*args, **kwargs)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    with pytest.MonkeyPatch.context() as patch:
        folder = tmp_path_factory.mktemp("cache")
        patch.setenv(onnx.CACHE_ENV, str(folder))
        yield folder


@pytest.fixture(scope="module")
def pair(cache):
    """DISK in float32 on torch, and the same on ONNX Runtime (exported into ``cache``)."""
    reference = DiskExtractor(torch.device("cpu"), "float32")
    runtime = DiskExtractor(torch.device("cpu"), "float32")
    runtime.use_backend("onnxruntime")
    assert (reference.backend, runtime.backend) == ("torch", "onnxruntime")
    return reference, runtime


def keypoint_agreement(reference, runtime) -> tuple[float, np.ndarray]:
    """Share of the reference's keypoints the runtime finds, and the descriptor cosines at those."""
    index = {tuple(point): row for row, point in enumerate(runtime.points.tolist())}
    common = [(row, index[tuple(point)]) for row, point in enumerate(reference.points.tolist())
              if tuple(point) in index]
    mine, theirs = (list(rows) for rows in zip(*common, strict=True))
    cosines = (reference.descriptors[mine] * runtime.descriptors[theirs]).sum(1).numpy()
    return len(common) / len(reference), cosines


@needs_photos
@pytest.mark.parametrize(("path", "size"), PHOTOS, ids=["snowmiku", "lund_door"])
def test_the_runtime_gives_the_torch_heatmap_keypoints_and_descriptors(pair, path, size):
    reference, runtime = pair
    image = photo(path, size)
    with torch.inference_mode():
        heat, dense = reference._dense(image[None])
        heat_runtime, dense_runtime = runtime._dense(image[None])
        _, heat_sparse = runtime._sparse(image[None])
    span = float(heat.max() - heat.min())
    assert heat_runtime.shape == heat.shape == (1, 1, size[1], size[0])
    assert float((heat_runtime - heat).abs().max()) <= HEATMAP_SHARE * span
    assert float((heat_sparse - heat).abs().max()) <= HEATMAP_SHARE * span
    cosine = (F.normalize(dense[0], dim=0) * F.normalize(dense_runtime[0], dim=0)).sum(0)
    assert float(cosine.min()) >= MIN_COSINE
    for with_dense in (True, False):
        expected = reference.detect(image, 2048, with_dense=with_dense)
        found = runtime.detect(image, 2048, with_dense=with_dense)
        share, cosines = keypoint_agreement(expected, found)
        assert len(found) == len(expected) and share >= KEYPOINT_SHARE
        assert cosines.min() >= MIN_COSINE
        if with_dense:
            assert found.dense.shape == expected.dense.shape
            assert float((found.dense * expected.dense).sum(-1).min()) >= MIN_COSINE


def test_a_second_extractor_reuses_the_cached_export(pair, cache, monkeypatch):
    exports = CountedExports(monkeypatch)
    again = DiskExtractor(torch.device("cpu"), "float32")
    again.use_backend("auto")
    assert again.backend == "onnxruntime" and exports.calls == 0
    assert sorted(path.name.split("-")[1] for path in (cache / "onnx").iterdir()) == ["dense", "sparse"]


def test_the_export_is_keyed_by_the_weight_file(tmp_path, monkeypatch):
    exports = CountedExports(monkeypatch)
    weights = tmp_path / "weights.pth"
    weights.write_bytes(b"first weights")
    torch.manual_seed(0)
    module = torch.nn.Conv2d(3, 2, 3, padding=1).eval()
    example = torch.zeros(1, 3, 8, 8)
    first = onnx.cached_export(module, example, "probe", weights, ("out",), tmp_path / "cache")
    assert onnx.cached_export(module, example, "probe", weights, ("out",), tmp_path / "cache") == first
    assert exports.calls == 1
    weights.write_bytes(b"other weights")
    second = onnx.cached_export(module, example, "probe", weights, ("out",), tmp_path / "cache")
    assert second != first and exports.calls == 2
    assert sorted(path.name for path in (tmp_path / "cache").iterdir()) == sorted([first.name, second.name])
    assert onnx.export_key(weights, "probe") != onnx.export_key(weights, "other")
    assert onnx.export_key(weights, "probe", "code") != onnx.export_key(weights, "probe", "changed code")
    # the export runs the module: another shape than the example's gives the module's own output
    image = torch.rand(1, 3, 20, 36)
    (output,) = onnx.OnnxNetwork(second)(image)
    with torch.inference_mode():
        assert torch.allclose(output, module(image), atol=1e-5)


def test_a_cache_folder_that_cannot_be_written_is_one_error_naming_the_setting(tmp_path):
    weights = tmp_path / "weights.pth"
    weights.write_bytes(b"weights")
    blocked = tmp_path / "a file"
    blocked.write_text("not a folder")
    module = torch.nn.Conv2d(3, 2, 3, padding=1).eval()
    with pytest.raises(ExtractorError, match="cannot write the ONNX export to .*a file.*set GSFF_CACHE_DIR"):
        onnx.cached_export(module, torch.zeros(1, 3, 8, 8), "probe", weights, ("out",), blocked)


class Stub(Extractor):
    name, dim = "stub", 4

    def describe(self, image, points):
        raise NotImplementedError

    def detect(self, image, num_keypoints=2048, with_dense=False):
        raise NotImplementedError


def test_onnxruntime_where_the_extractor_has_no_export_is_an_error_and_auto_stays_on_torch():
    stub = Stub(torch.device("cpu"), "float32")
    with pytest.raises(ExtractorError, match="runs DISK on the CPU in float32 only.*use feature backend torch"):
        stub.use_backend("onnxruntime")
    with pytest.raises(ExtractorError, match="unknown; use one of torch, onnxruntime, auto"):
        stub.use_backend("tensorrt")
    stub.use_backend("auto")
    assert stub.backend == "torch"


def test_a_missing_runtime_falls_back_to_torch_with_one_line(monkeypatch, caplog):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # its import raises ImportError
    monkeypatch.setattr(onnx, "_MISSING", [])
    logger.addHandler(caplog.handler)
    caplog.set_level(logging.WARNING, logger="gsff_plugin")
    try:
        extractors = [DiskExtractor(torch.device("cpu"), "float32") for _ in range(2)]
        for extractor, backend in zip(extractors, ("onnxruntime", "auto"), strict=True):
            extractor.use_backend(backend)
    finally:
        logger.removeHandler(caplog.handler)
    assert [extractor.backend for extractor in extractors] == ["torch", "torch"]
    assert not extractors[0].onnx
    lines = [record.getMessage() for record in caplog.records]
    assert len(lines) == 1 and "the feature network runs in torch; pip install onnxruntime onnx" in lines[0]


TELEMETRY_PROBE = """
import os, sys, torch
if sys.argv[1] == "package":
    from gsff_plugin.features.disk import DiskExtractor
    extractor = DiskExtractor(torch.device("cpu"), "float32")
    extractor.use_backend("onnxruntime")
    extractor.detect(torch.rand(3, 64, 64), 16)
    print(os.environ.get("ORT_DISABLE_TELEMETRY"))
else:
    import onnxruntime
    onnxruntime.InferenceSession(sys.argv[2], providers=["CPUExecutionProvider"])
"""


def test_the_runtimes_telemetry_is_off_and_leaves_nothing_in_tmpdir(pair, cache, tmp_path):
    # oracle: ONNX Runtime imported bare, without the variable, keeps its session file in TMPDIR
    pair[1].detect(torch.rand(3, 64, 64), 16)  # the keypoint graph exported into the cache
    (exported,) = cache.glob("onnx/disk-sparse-*.onnx")
    # without CI too: ONNX Runtime keeps its telemetry off where CI is set
    env = {key: value for key, value in os.environ.items() if key not in (onnx.TELEMETRY_ENV, "CI")}
    (bare := tmp_path / "bare").mkdir()
    (mine := tmp_path / "package").mkdir()
    subprocess.run([sys.executable, "-c", TELEMETRY_PROBE, "bare", str(exported)], env={**env, "TMPDIR": str(bare)},
                   check=True)
    if not list(bare.iterdir()):
        pytest.skip("this ONNX Runtime keeps no file in TMPDIR with its telemetry on")
    printed = subprocess.run([sys.executable, "-c", TELEMETRY_PROBE, "package"], check=True, capture_output=True,
                             text=True, env={**env, "TMPDIR": str(mine), onnx.CACHE_ENV: str(cache)}).stdout
    assert printed.split() == ["1"] and list(mine.iterdir()) == []
