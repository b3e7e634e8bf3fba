"""What the benchmark scripts share: the data folder, markdown tables, timing and memory helpers, and the scenes
(synthetic and real) that the accuracy and confidence-gate benchmarks prepare once into a work folder.

The shared data folder (real scenes in its ``real/``): ``--data``, default ``$GSFF_DATA``, else
``../shared/data`` beside the checkout.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gsff_plugin.adapters.real_scenes as real_scenes
import torch
from gsff_plugin.adapters import load_image
from gsff_plugin.adapters.real_scenes import (
    SceneFiles,
    prepare_lund_door,
    prepare_snowmiku,
    prepare_snowmiku_colmap,
    read_scene,
)
from gsff_plugin.adapters.synthetic_io import write_scene

import gsff_plugin.synthetic as synthetic_package
from gsff_plugin.errors import InvalidConfigError
from gsff_plugin.features import get_extractor
from gsff_plugin.memory import resident_kib
from gsff_plugin.pipelines.sfm_map import build_sfm_map
from gsff_plugin.raster import view_max_weights
from gsff_plugin.synthetic import make_scene
from gsff_plugin.synthetic.room import room_view

CHECKOUT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = Path(os.environ.get("GSFF_DATA") or CHECKOUT.parent / "shared" / "data")


# ---- the data folder -------------------------------------------------------------------------------------------


def add_data_argument(parser: argparse.ArgumentParser) -> None:
    """``--data``: the shared data folder (default ``$GSFF_DATA``, else ``../shared/data`` beside the checkout)."""
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help="the shared data folder, real scenes in its real/ (default: $GSFF_DATA, else "
                             f"../shared/data beside the checkout: {DEFAULT_DATA})")


# ---- markdown tables -------------------------------------------------------------------------------------------


def markdown_row(cells: Iterable) -> str:
    """``| a | b |`` (cells as ``str`` gives them)."""
    return "| " + " | ".join(str(cell) for cell in cells) + " |"


def markdown_table(header: Sequence[str], rows: Iterable[Iterable], align: str = "---") -> str:
    """A markdown table: the header, the rule (``align`` per column, e.g. ``---:`` for right) and the rows."""
    return "\n".join([markdown_row(header), "|" + f"{align}|" * len(header), *map(markdown_row, rows)])


# ---- timing and memory -----------------------------------------------------------------------------------------


def synchronize(device: torch.device | str) -> None:
    """Wait for the device's queued work (CUDA); nothing on the CPU."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def timed(fn: Callable[[], object], device: torch.device | str = "cpu", repeats: int = 1,
          warmup: bool = False) -> tuple[object, list[float]]:
    """``(the last result, wall seconds of each of ``repeats`` calls)`` of ``fn()``, the device synchronized
    around each call; ``warmup``: one untimed call first."""
    if warmup:
        fn()
    seconds, result = [], None
    for _ in range(repeats):
        synchronize(device)
        start = time.perf_counter()
        result = fn()
        synchronize(device)
        seconds.append(time.perf_counter() - start)
    return result, seconds


def ms(seconds: Sequence[float]) -> str:
    """``"median (min)"`` in milliseconds: on a shared CPU the minimum is the cost without contention."""
    return f"{1e3 * statistics.median(seconds):7.1f} ({1e3 * min(seconds):6.1f})"


def path_mb(path: Path) -> float:
    """MB (10^6 bytes) a file takes, or every file under a folder."""
    if not path.is_dir():
        return path.stat().st_size / 1e6
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 1e6


def rss() -> int:
    """This process's resident memory now, bytes."""
    return 1024 * resident_kib("VmRSS")


class PeakMemory:
    """Peak memory above the level at entry (``bytes`` after the block): CUDA max allocated, or the resident set
    sampled every 2 ms."""

    def __init__(self, device: torch.device):
        self.device = device

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.start = torch.cuda.memory_allocated()
        else:
            self.start = self.peak = rss()
            self.running = True
            self.thread = threading.Thread(target=self._sample, daemon=True)
            self.thread.start()
        return self

    def _sample(self):
        while self.running:
            self.peak = max(self.peak, rss())
            time.sleep(0.002)

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            self.bytes = torch.cuda.max_memory_allocated() - self.start
        else:
            self.running = False
            self.thread.join()
            self.bytes = max(self.peak, rss()) - self.start


def time_view(gaussians, width, height, backend, budget, tau, views, device):
    """``view_max_weights`` over the first ``views`` cameras of ``synthetic.room.room_view``: (median wall s,
    median process CPU s, max peak bytes, the last ViewHits)."""
    times, cpu_times, peaks, hits = [], [], [], None
    for index in range(views):
        K, pose = room_view(index, width, height)
        with PeakMemory(device) as memory:
            start, cpu_start = time.perf_counter(), time.process_time()
            hits = view_max_weights(gaussians, K, pose, width, height, tau=tau, backend=backend, budget=budget)
            synchronize(device)
            times.append(time.perf_counter() - start)
            cpu_times.append(time.process_time() - cpu_start)
        peaks.append(memory.bytes)
    return statistics.median(times), statistics.median(cpu_times), max(peaks), hits


# ---- scenes prepared once into a work folder -------------------------------------------------------------------


@dataclass(frozen=True)
class SceneSpec:
    """One scene of a suite. ``kind``: synthetic | lund_door | snowmiku | snowmiku_colmap.

    Synthetic: ``preset``, ``seed`` and ``overrides`` of ``make_scene`` (num_train, num_query, num_gaussians,
    size). lund_door: the leave-one-out ``folds`` (indices of the held-out photo). snowmiku*: ``map_every``
    (every n-th training photo goes into the map).
    """

    name: str
    kind: str
    preset: str = ""
    seed: int = 0
    overrides: dict = field(default_factory=dict)
    folds: tuple[int, ...] = ()
    map_every: int = 1


def synthetic(preset: str, seed: int, **overrides) -> SceneSpec:
    return SceneSpec(f"synthetic-{preset}-{seed}", "synthetic", preset, seed, overrides)


def source_digest(*modules) -> str:
    """8 hex digits of the source files of ``modules`` (packages: every .py file in them): a scene cached under
    an older version of the code that makes it is not reused."""
    digest = hashlib.sha1()
    for module in modules:
        path = Path(module.__file__)
        files = sorted(path.parent.glob("*.py")) if path.name == "__init__.py" else [path]
        for file in files:
            digest.update(file.read_bytes())
    return digest.hexdigest()[:8]


def sfm_triangulation(extractor: str, device: str = "cpu", max_size: int = 640):
    """``triangulate(views) -> (xyz, rgb)`` for ``real_scenes.prepare_snowmiku``: the SfM map's points of the
    views (``extractor``'s keypoints, COLMAP's triangulator at the known poses)."""

    def triangulate(views):
        sfm = build_sfm_map(views, lambda v: load_image(v).to(device), get_extractor(extractor, device), max_size)
        return sfm.xyz, sfm.rgb

    return triangulate


def prepare(spec: SceneSpec, work: Path, extractor: str, data: Path) -> list[SceneFiles]:
    """The scene folder(s) of ``spec`` in ``work`` (made once per version of the code that makes them, then
    reused): one per lund_door fold. ``data``: the shared data folder (real scenes in ``data/real``)."""
    if spec.kind == "synthetic":
        root = work / "scenes" / source_digest(synthetic_package)
        key = "".join(f"-{k}{v[0]}x{v[1]}" if k == "size" else f"-{k}{v}" for k, v in sorted(spec.overrides.items()))
        folder = root / f"{spec.name}{key}"
        if not folder.is_dir():
            write_scene(make_scene(spec.preset, seed=spec.seed, **spec.overrides), folder)
        return [read_scene(folder)]
    root = work / "scenes" / source_digest(real_scenes)
    if spec.kind == "lund_door":
        folders = [root / f"lund_door-fold{fold}" for fold in spec.folds]
        return [read_scene(f) if f.is_dir() else prepare_lund_door(f, fold, data / "real" / "lund_door")
                for f, fold in zip(folders, spec.folds, strict=True)]
    if spec.kind == "snowmiku":
        folder = root / f"snowmiku-every{spec.map_every}-{extractor}"
        return [read_scene(folder) if folder.is_dir() else prepare_snowmiku(
            folder, data / "real" / "snowmiku", sfm_triangulation(extractor), map_every=spec.map_every)]
    if spec.kind == "snowmiku_colmap":
        folder = root / f"snowmiku_colmap-every{spec.map_every}"
        return [read_scene(folder) if folder.is_dir() else prepare_snowmiku_colmap(
            folder, data / "real" / "snowmiku_colmap", map_every=spec.map_every)]
    raise InvalidConfigError(f"unknown scene kind {spec.kind!r}: synthetic, lund_door, snowmiku or snowmiku_colmap")


class SharedDetections:
    """While active (``with``), ``extractor.detect`` is memoised by image content, across every ``with`` block of
    this object (one object per scene: the rows share the query keypoints); ``seconds`` keeps each first call's
    time."""

    def __init__(self, extractor) -> None:
        self.extractor = extractor
        self.cache: dict = {}
        self.seconds: dict = {}
        self.last_key = None

    def __enter__(self) -> SharedDetections:
        original = self.extractor.detect

        def detect(image, num_keypoints=2048, with_dense=False):
            digest = hashlib.sha1(image.detach().cpu().contiguous().numpy().tobytes()).hexdigest()
            key = (digest, tuple(image.shape), int(num_keypoints), bool(with_dense))
            if key not in self.cache:
                start = time.perf_counter()
                self.cache[key] = original(image, num_keypoints=num_keypoints, with_dense=with_dense)
                self.seconds[key] = time.perf_counter() - start
            self.last_key = key
            return self.cache[key]

        self.extractor.detect = detect
        return self

    def __exit__(self, *exc) -> None:
        del self.extractor.detect
