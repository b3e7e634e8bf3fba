"""The Ray backend (``pip install "gsff-plugin[distributed]"``): map-build chunks as Ray tasks and batch
localization on Ray actors. Imported only when ``--workers`` or ``--ray-address`` is given
(``mapreduce.make_executor``).

Tasks get the job (Gaussians, weight sets, views) through the object store, put once per stage with
``ray.put``; a task asks for one GPU when the cluster has GPUs (else one CPU) and is retried ``max_retries``
times if its worker dies. The partials are merged in ``executors.tree_reduce``'s fixed tree, by Ray tasks
next to the data, so only the final result comes to the driver; ``imap`` instead brings each task's result to
the driver, in order, one at a time (point refinement's windows). docs/DISTRIBUTED.md has the set-up.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from ..errors import GSFFError
from ..executors import FAN_IN, tree_reduce
from ..progress import progress
from .localize import QueryLocalizer

MAX_RETRIES = 3
"""Times a task whose worker died is run again (Ray's ``max_retries``); an actor is restarted as often."""


def import_ray():
    """The ``ray`` module, or a GSFFError saying how to install it."""
    try:
        import ray
    except ImportError as error:
        raise GSFFError(
            "--workers / --ray-address need Ray: pip install 'gsff-plugin[distributed]' (or pip install 'ray>=2.40')"
        ) from error
    return ray


def _run_chunk(fn: Callable, shared: Any, item: Any) -> Any:
    return fn(shared, item)


def _merge_group(merge: Callable, *parts: Any) -> Any:
    return merge(list(parts))


class RayExecutor:
    """``executors.Executor`` on Ray: a local Ray with ``workers`` CPUs, or the cluster at ``address``.

    An already initialised Ray (``ray.init`` by the caller) is used as it is. ``slots``: the cluster's GPUs if
    it has any (one per task), else its CPUs.
    """

    def __init__(self, workers: int | None = None, address: str | None = None, max_retries: int = MAX_RETRIES):
        ray = import_ray()
        if not ray.is_initialized():
            if address is not None:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        resources = ray.cluster_resources()
        gpus = int(resources.get("GPU", 0))
        self.ray = ray
        self.num_gpus = 1 if gpus else 0
        self.slots = gpus or max(1, int(resources.get("CPU", 1)))
        self.max_retries = max_retries

    def options(self) -> dict:
        return {"num_cpus": 1, "num_gpus": self.num_gpus, "max_retries": self.max_retries}

    def _submit(self, fn: Callable, items: Sequence, shared: Any) -> list:
        task = self.ray.remote(_run_chunk).options(**self.options())
        shared_ref = self.ray.put(shared)
        return [task.remote(fn, shared_ref, item) for item in items]

    def map(self, fn: Callable, items: Sequence, shared: Any) -> list:
        return list(self.imap(fn, items, shared))

    def imap(self, fn: Callable, items: Sequence, shared: Any) -> Iterator:
        """All tasks submitted at once; their results fetched in the items' order, each reference dropped once
        fetched (so the object store frees it)."""
        refs = self._submit(fn, items, shared)
        for index in progress(range(len(refs)), desc="tasks", unit="task"):
            ref, refs[index] = refs[index], None
            yield self.ray.get(ref)

    def map_reduce(self, fn: Callable, merge: Callable, items: Sequence, shared: Any) -> Any:
        merge_task = self.ray.remote(_merge_group).options(num_cpus=1, max_retries=self.max_retries)
        refs = self._submit(fn, items, shared)
        return self.ray.get(tree_reduce(lambda group: merge_task.remote(merge, *group), refs, FAN_IN))

    def localize(self, map_dir: str | Path, images_dir: str | Path, queries: list, config, device: str) -> list:
        """``QueryLocalizer.localize`` for every ``(name, camera)`` of ``queries`` on ``slots`` actors that each
        load the map once; the results in the order of ``queries``."""
        from ray.util import ActorPool

        actor = self.ray.remote(QueryLocalizer).options(
            num_cpus=1, num_gpus=self.num_gpus, max_restarts=self.max_retries, max_task_retries=self.max_retries
        )
        actors = [actor.remote(str(map_dir), str(images_dir), config, device)
                  for _ in range(min(self.slots, max(1, len(queries))))]
        pool = ActorPool(actors)
        results = pool.map(lambda a, query: a.localize.remote(*query), queries)
        results = list(progress(results, desc="localize", total=len(queries), unit="query"))
        for a in actors:
            self.ray.kill(a)
        return results
