"""A map build's per-view stages as map-reduce over chunks of views, for any ``executors.Executor``.

Map: a chunk's weight sets (``aggregation.aggregate_weights(..., view_ids=chunk)``) or registration sums
(``registration.descriptor_sums``); reduce: ``aggregation.merge_weight_sets`` / ``registration.
merge_descriptor_sums``. The same functions make the single-process build (one chunk of all views), so a
distributed build has the same weight sets, selection and tracks, and descriptors within float32 rounding.

The jobs are picklable and self-contained: a worker gets the job once (the Gaussians or weight sets, on the
CPU) and a chunk of view ids; it works on its own device (``device``, resolved on the worker), makes the
extractor by name and reads the images from the views' paths (a path every worker can read).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..adapters import load_image
from ..aggregation import WeightSets, aggregate_weights, merge_weight_sets
from ..devices import resolve_device
from ..errors import InvalidConfigError
from ..executors import Executor, view_chunks
from ..features import get_extractor
from ..gaussians import Gaussians
from ..registration import DescriptorSums, descriptor_sums, finish_descriptors, merge_descriptor_sums
from ..views import View


@dataclass(frozen=True)
class AggregationJob:
    """Aggregate ``gaussians`` (on the CPU) over chunks of ``views``."""

    gaussians: Gaussians
    views: Sequence[View]
    tau: float
    backend: str
    device: str


def aggregate_chunk(job: AggregationJob, view_ids: Sequence[int]) -> WeightSets:
    """The weight sets of the job's Gaussians over the views ``view_ids``, on the CPU."""
    device = resolve_device(job.device)
    sets = aggregate_weights(job.gaussians.to(device), job.views, tau=job.tau, backend=job.backend, view_ids=view_ids)
    return sets.to("cpu")


@dataclass
class Aggregator:
    """``sampling.AggregateFn`` that runs the aggregation on ``executor``; ``device``: the workers' device."""

    executor: Executor
    device: str = "auto"

    def __call__(self, gaussians: Gaussians, views: Sequence[View], tau: float, backend: str) -> WeightSets:
        job = AggregationJob(gaussians.to("cpu"), list(views), tau, backend, self.device)
        chunks = view_chunks(len(views), self.executor.slots)
        return self.executor.map_reduce(aggregate_chunk, merge_weight_sets, chunks, job).to(gaussians.device)


@dataclass(frozen=True)
class RegistrationJob:
    """Register the descriptors of ``weight_sets`` (on the CPU) with the extractor named ``extractor``."""

    weight_sets: WeightSets
    views: Sequence[View]
    extractor: str
    sample_at: str
    means: torch.Tensor | None
    device: str
    precision: str = "float32"


def register_chunk(job: RegistrationJob, view_ids: Sequence[int]) -> DescriptorSums:
    """The registration sums of the views ``view_ids``, on the CPU (images read with ``adapters.load_image``)."""
    device = resolve_device(job.device)
    extractor = get_extractor(job.extractor, device, job.precision)
    sums = descriptor_sums(
        job.weight_sets.to(device), extractor.describe, lambda view: load_image(view).to(device), job.views,
        view_ids=view_ids, sample_at=job.sample_at, means=None if job.means is None else job.means.to(device),
    )
    return DescriptorSums(rows=sums.rows.cpu(), sums=sums.sums.cpu())


def register_descriptors_on(executor: Executor, weight_sets: WeightSets, views: Sequence[View], extractor: str,
                            sample_at: str, means: torch.Tensor | None, device: str = "auto",
                            precision: str = "float32") -> torch.Tensor:
    """``registration.register_descriptors`` run on ``executor``: (M, D) descriptors on the weight sets' device;
    ``precision``: the extractor's arithmetic (``features.PRECISIONS``)."""
    job = RegistrationJob(weight_sets.to("cpu"), list(views), extractor, sample_at,
                          None if means is None else means.cpu(), device, precision)
    total = executor.map_reduce(register_chunk, merge_descriptor_sums, view_chunks(len(views), executor.slots), job)
    return finish_descriptors(total, len(weight_sets)).to(weight_sets.device)


def make_executor(workers: int | None = None, ray_address: str | None = None) -> Executor | None:
    """None (the plain single-process path) unless ``workers`` (a local Ray with that many CPU workers) or
    ``ray_address`` (a running Ray cluster, or "auto") is given; then a ``ray_backend.RayExecutor`` (the only
    place that imports Ray)."""
    if workers is None and ray_address is None:
        return None
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise InvalidConfigError(f"workers = {workers!r} must be an integer >= 1 (--workers)")
    from .ray_backend import RayExecutor

    return RayExecutor(workers=workers, address=ray_address)
