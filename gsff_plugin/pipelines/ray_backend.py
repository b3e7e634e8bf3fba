"""The Ray backend (``pip install "gsff-plugin[distributed]"``): ``executors.Executor`` on Ray, with map-build
chunks as Ray tasks and ``actor_map`` on Ray actors (what a batch of queries runs on). ``make_executor`` makes
it only when ``--workers`` or ``--ray-address`` is given; Ray itself is imported only then (``import_ray``), so
this module imports without Ray installed.

Tasks get the job (Gaussians, weight sets, views) through the object store, put once per stage with
``ray.put``; a task asks for one GPU when the cluster has GPUs (else one CPU) and is retried ``max_retries``
times if its worker dies. The partials are merged in ``executors.tree_reduce``'s fixed tree, by Ray tasks
next to the data, so only the final result comes to the driver; ``imap`` instead brings each task's result to
the driver, in order, one at a time (point refinement's windows). docs/DISTRIBUTED.md has the set-up.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from ..config import RunSettings
from ..errors import GSFFError
from ..executors import FAN_IN, Executor, tree_reduce
from ..progress import progress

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


@contextlib.contextmanager
def _own_errors(ray) -> Iterator[None]:
    """A task's ``GSFFError`` or ``OSError`` raised as itself (its one line), not as Ray's ``RayTaskError`` that
    wraps it with the remote traceback; any other error of a task stays Ray's, traceback included (a bug)."""
    try:
        yield
    except ray.exceptions.RayTaskError as error:
        if isinstance(error.cause, GSFFError | OSError):
            raise error.cause from None
        raise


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
            with _own_errors(self.ray):
                result = self.ray.get(ref)
            yield result

    def map_reduce(self, fn: Callable, merge: Callable, items: Sequence, shared: Any) -> Any:
        merge_task = self.ray.remote(_merge_group).options(num_cpus=1, max_retries=self.max_retries)
        refs = self._submit(fn, items, shared)
        with _own_errors(self.ray):
            return self.ray.get(tree_reduce(lambda group: merge_task.remote(merge, *group), refs, FAN_IN))

    def actor_map(self, actor_class: Callable[..., Any], init_args: tuple, method_name: str,
                  items: Sequence[tuple]) -> Iterator:
        """``min(slots, len(items))`` actors of ``actor_class(*init_args)`` (each with ``options``' resources,
        restarted and its calls retried ``max_retries`` times if it dies), the calls spread over them as they
        free up; the results in the items' order. The actors are killed when the iteration ends or stops."""
        from ray.util import ActorPool

        actor = self.ray.remote(actor_class).options(
            num_cpus=1, num_gpus=self.num_gpus, max_restarts=self.max_retries, max_task_retries=self.max_retries
        )
        actors = [actor.remote(*init_args) for _ in range(min(self.slots, max(1, len(items))))]
        try:
            results = iter(ActorPool(actors).map(lambda a, item: getattr(a, method_name).remote(*item), items))
            for _ in progress(range(len(items)), desc=method_name, unit="call"):
                with _own_errors(self.ray):
                    result = next(results)
                yield result
        finally:
            for a in actors:
                self.ray.kill(a)


def make_executor(run: RunSettings) -> Executor | None:
    """None (the plain single-process path) unless ``run.workers`` (a local Ray with that many CPU workers) or
    ``run.ray_address`` (a running Ray cluster, or "auto") is given; then a ``RayExecutor`` (Ray imported then; a
    GSFFError saying how to install it if it is missing)."""
    if run.workers is None and run.ray_address is None:
        return None
    return RayExecutor(workers=run.workers, address=run.ray_address)
