"""A map build's per-view stages as map-reduce over chunks of views, for any ``executors.Executor``.

Map: a chunk's weight sets (``aggregation.aggregate_weights(..., view_ids=chunk)``) or registration sums
(``registration.descriptor_sums``); reduce: ``aggregation.merge_weight_sets`` / ``registration.
merge_descriptor_sums``. The same functions make the single-process build (one chunk of all views), so a
distributed build has the same weight sets, selection and tracks, and descriptors within float32 rounding.

The jobs are picklable and self-contained: a worker gets the job once (the Gaussians or weight sets, on the
CPU) and a chunk of view ids; it works on its own device (``device``, resolved on the worker), makes the
extractor by name and reads the images from the views' paths (a path every worker can read).

Point refinement (``point_refinement``): registration's tasks also return the windows of the first window
cache's pairs in their chunk of views (gathered from the dense maps they compute anyway), which the driver writes
into that cache; a further cache is filled by tasks over chunks of its views (``WindowFiller``). The driver
refines, as in one process.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .. import logger
from ..adapters import load_image
from ..build.aggregate import WeightSets, aggregate_weights, merge_weight_sets
from ..build.register import DescriptorSums, descriptor_sums, finish_descriptors, merge_descriptor_sums
from ..build.view_agreement import PairFeatures
from ..build.window_cache import Pairs, WindowCache, WindowPart
from ..devices import resolve_device
from ..executors import FAN_IN, Executor, view_chunks
from ..features import get_extractor
from ..gaussians import Gaussians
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
    """Register the descriptors of ``weight_sets`` (on the CPU) with the extractor named ``extractor``; with
    ``pairs`` also gather the windows of radius ``radius`` of those (point, view) pairs (``WindowCache``); with
    ``pair_entries`` keep those entries' features (``register.descriptor_sums``)."""

    weight_sets: WeightSets
    views: Sequence[View]
    extractor: str
    sample_at: str
    means: torch.Tensor | None
    device: str
    precision: str = "float32"
    backend: str = "torch"
    pairs: Pairs | None = None
    radius: int = 0
    pair_entries: torch.Tensor | None = None


def register_chunk(job: RegistrationJob, view_ids: Sequence[int]) -> DescriptorSums | tuple[DescriptorSums, WindowPart]:
    """The registration sums of the views ``view_ids``, on the CPU (images read with ``adapters.load_image``); with
    ``job.pairs`` also the windows of the pairs whose view is in ``view_ids`` (features sampled from the dense maps,
    as ``registration.descriptor_sums`` does with a ``dense_fn``)."""
    device = resolve_device(job.device)
    extractor = get_extractor(job.extractor, device, job.precision, job.backend)
    cache = None if job.pairs is None else WindowCache(job.pairs, job.views, job.radius, extractor.dim)
    parts = []
    sums = descriptor_sums(
        job.weight_sets.to(device), extractor.describe, lambda view: load_image(view).to(device), job.views,
        view_ids=view_ids, sample_at=job.sample_at, means=None if job.means is None else job.means.to(device),
        dense_fn=None if cache is None else extractor.dense_descriptors,
        on_dense=None if cache is None else lambda v, dense: parts.append(cache.gather(v, dense)),
        pair_entries=None if job.pair_entries is None else job.pair_entries.to(device),
    )
    sums = DescriptorSums(rows=sums.rows.cpu(), sums=sums.sums.cpu(),
                          pairs=None if sums.pairs is None else sums.pairs.cpu())
    return sums if cache is None else (sums, cache.join(parts))


def register_descriptors_on(executor: Executor, weight_sets: WeightSets, views: Sequence[View], extractor: str,
                            sample_at: str, means: torch.Tensor | None, device: str = "auto",
                            precision: str = "float32", backend: str = "torch",
                            cache: WindowCache | None = None, pairs: PairFeatures | None = None) -> torch.Tensor:
    """``registration.register_descriptors`` run on ``executor``: (M, D) descriptors on the weight sets' device;
    ``precision``: the extractor's arithmetic (``features.PRECISIONS``), ``backend`` what runs its network
    (``features.BACKENDS``). With ``cache`` (the first window cache of
    the point refinement; needs ``means``) the tasks' windows are written into it as they come and the result is
    the un-normalised sums; their partials are merged on the driver, ``FAN_IN`` at a time. ``pairs``: its
    ``features`` are set, as ``register_descriptors`` does."""
    job = RegistrationJob(weight_sets.to("cpu"), list(views), extractor, sample_at,
                          None if means is None else means.cpu(), device, precision, backend,
                          None if cache is None else cache.pairs.to("cpu"), 0 if cache is None else cache.radius,
                          None if pairs is None else pairs.entries.cpu())
    chunks = view_chunks(len(views), executor.slots)
    if cache is None:
        total = executor.map_reduce(register_chunk, merge_descriptor_sums, chunks, job)
    else:
        pending = []
        for sums, part in executor.imap(register_chunk, chunks, job):
            cache.write(part)
            pending.append(sums)
            if len(pending) == FAN_IN:
                pending = [merge_descriptor_sums(pending)]
        total = merge_descriptor_sums(pending)
    if pairs is not None:
        pairs.features = total.pairs.to(weight_sets.device)
    return finish_descriptors(total, len(weight_sets), normalized=cache is None).to(weight_sets.device)


@dataclass(frozen=True)
class WindowJob:
    """Gather the windows of radius ``radius`` of ``pairs`` in ``views`` (all on the CPU), with the extractor
    named ``extractor``'s dense maps."""

    pairs: Pairs
    views: Sequence[View]
    radius: int
    extractor: str
    device: str
    precision: str
    backend: str = "torch"


def window_chunk(job: WindowJob, view_ids: Sequence[int]) -> WindowPart:
    """The windows of the job's pairs in the views ``view_ids`` (``WindowCache.gather``, ``join``), on the CPU."""
    device = resolve_device(job.device)
    extractor = get_extractor(job.extractor, device, job.precision, job.backend)
    cache = WindowCache(job.pairs, job.views, job.radius, extractor.dim)
    return cache.join([cache.gather(v, extractor.dense_descriptors(load_image(job.views[v]).to(device)))
                       for v in view_ids])


@dataclass
class WindowFiller:
    """The point refinement's ``fill`` on ``executor``: a cache's pass over its views as tasks over chunks of
    them (``window_chunk``), each task's windows written into the cache as they come."""

    executor: Executor
    extractor: str
    device: str = "auto"
    precision: str = "float32"
    backend: str = "torch"

    def __call__(self, cache: WindowCache, desc: str) -> None:
        needed = cache.needed_views()
        chunks = [[needed[i] for i in chunk] for chunk in view_chunks(len(needed), self.executor.slots)]
        logger.info("%s: %d views in %d tasks", desc, len(needed), len(chunks))
        job = WindowJob(cache.pairs.to("cpu"), list(cache.views), cache.radius, self.extractor, self.device,
                        self.precision, self.backend)
        for part in self.executor.imap(window_chunk, chunks, job):
            cache.write(part)
