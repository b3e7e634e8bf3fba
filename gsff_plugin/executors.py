"""Where the map-reduce stages of a build and the queries of a batch run: in this process (``LocalExecutor``) or
on Ray (``RayExecutor`` in ``gsff_plugin.pipelines.ray_backend``, made by its ``make_executor`` only when asked
for: the default path never imports Ray).

An executor runs ``fn(shared, item)`` for every item (a chunk of view ids) and reduces the partial results with
``merge(list_of_partials)`` in a fixed tree (groups of ``FAN_IN`` consecutive partials, level by level), so the
result depends on the chunks only, never on which worker finished first; or hands the results out one at a
time, in the items' order (``imap``: what the caller writes somewhere as they come, such as point refinement's
windows). ``actor_map`` is the same for work with a costly set-up (a loaded map): ``actor_class(*init_args)`` is
made once per worker and its method called once per item.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol, TypeVar

from .progress import progress

T = TypeVar("T")
FAN_IN = 8
"""Partials merged together at each level of the reduce tree."""
CHUNK_VIEWS = 32
"""Most views per chunk (a worker's memory grows with its chunk: hits, images and features of these views)."""


class Executor(Protocol):
    slots: int
    """Chunks that run at the same time (worker processes or GPUs)."""

    def map_reduce(self, fn: Callable[[Any, Any], T], merge: Callable[[list[T]], T], items: Sequence,
                   shared: Any) -> T: ...

    def map(self, fn: Callable[[Any, Any], T], items: Sequence, shared: Any) -> list[T]:
        """``[fn(shared, item) for item in items]``, in the items' order."""
        ...

    def imap(self, fn: Callable[[Any, Any], T], items: Sequence, shared: Any) -> Iterator[T]:
        """``map``'s results one at a time, in the items' order, each dropped by the executor once handed out
        (the caller holds one result at a time, not all)."""
        ...

    def actor_map(self, actor_class: Callable[..., Any], init_args: tuple, method_name: str,
                  items: Sequence[tuple]) -> Iterator:
        """``getattr(actor, method_name)(*item)`` for every item (a tuple of the method's arguments), one at a
        time in the items' order, where ``actor = actor_class(*init_args)`` is made once per worker (at most one
        per item); what the method raises is raised here."""
        ...


def tree_reduce(merge_group: Callable[[list], T], partials: list, fan_in: int = FAN_IN) -> T:
    """Merge ``partials`` (at least one) in groups of ``fan_in`` consecutive ones, level by level, down to one
    (a group of one passes unmerged)."""
    if not partials:
        raise ValueError("tree_reduce: no partial results to merge")
    while len(partials) > 1:
        groups = [partials[i : i + fan_in] for i in range(0, len(partials), fan_in)]
        partials = [merge_group(group) if len(group) > 1 else group[0] for group in groups]
    return partials[0]


def view_chunks(num_views: int, slots: int, chunk_views: int = CHUNK_VIEWS) -> list[list[int]]:
    """Consecutive chunks of ``range(num_views)``, as even as possible: at least two per slot (so a slow chunk
    does not hold up the rest), at most ``chunk_views`` views each, never empty."""
    if num_views <= 0:
        return []
    count = min(num_views, max(2 * slots, -(-num_views // chunk_views)))
    bounds = [round(i * num_views / count) for i in range(count + 1)]
    return [list(range(bounds[i], bounds[i + 1])) for i in range(count)]


class LocalExecutor:
    """Runs every chunk in this process, one after the other (the reference of the distributed result)."""

    slots = 1

    def map(self, fn, items, shared):
        return list(self.imap(fn, items, shared))

    def imap(self, fn, items, shared):
        for item in progress(items, desc="tasks", total=len(items), unit="task"):
            yield fn(shared, item)

    def map_reduce(self, fn, merge, items, shared):
        return tree_reduce(merge, self.map(fn, items, shared))

    def actor_map(self, actor_class, init_args, method_name, items):
        """One actor, made before the first item is handed out."""
        method = getattr(actor_class(*init_args), method_name)
        for item in progress(items, desc=method_name, total=len(items), unit="call"):
            yield method(*item)
