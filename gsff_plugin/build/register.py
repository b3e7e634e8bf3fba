"""Feature registration (paper Sec. "Feature registration"): one descriptor per selected Gaussian.

z_n = sum over (i, j*) in P_n of softmax(W_n)_i * f_ij*, with f_ij* the L2-normalised feature of view i at
the argmax pixel j* (sampled at its centre (x + 0.5, y + 0.5), COLMAP convention), softmax over the raw
weights of W_n (temperature 1), and z_n stored L2-normalised. Every view's image is loaded and described
once, at all the points the selected Gaussians need in it.

Where the feature is sampled (``sample_at``): "argmax" is the paper's pixel j*; "centre" samples view i at the
sub-pixel projection of the Gaussian's centre (the 3D point the map stores), with the same views and
coefficients. The argmax pixel lies up to a few pixels off that projection (docs/METHOD.md), so "centre"
describes the image where the map point is; the localizer's refinement (``config.LocalizerConfig``'s
``refine_iterations``) relies on that. ``RegisterSettings`` holds the stage's knobs.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from ..errors import InputFileError, InvalidConfigError
from ..features import BACKEND_HELP, BACKENDS, DEFAULT_EXTRACTOR, PRECISIONS, available_extractors
from ..features.base import MIN_IMAGE_SIZE, sample_dense
from ..progress import progress
from ..settings import check_choice, check_integers
from ..views import View, project_to_view
from .aggregate import WeightSets
from .view_agreement import PairFeatures

DescribeFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""(image (3,H,W) float32 in [0,1], points (P,2) float32 COLMAP pixel coordinates) -> (P, D) descriptors."""
LoadImageFn = Callable[[View], torch.Tensor]
"""View -> its image (3, height, width) at the working resolution."""
DenseFn = Callable[[torch.Tensor], torch.Tensor]
"""image (3,H,W) float32 in [0,1] -> its dense descriptor map (D, H, W), L2-normalised along D."""
DenseHook = Callable[[int, torch.Tensor], None]
"""(view index, that view's dense map (D, H, W)): called once per view registration loads."""
SAMPLE_AT = ("argmax", "centre")
MIN_MAX_SIZE = 2 * MIN_IMAGE_SIZE
"""Smallest working resolution (longest edge, px) a build accepts: the extractors describe images of at least
MIN_IMAGE_SIZE px a side, which this keeps up to a 2:1 aspect; ``pipelines.build.check_inputs`` checks each
view's short side."""


@dataclass(frozen=True)
class RegisterSettings:
    """The feature registration's settings: which extractor describes the views, in what arithmetic, run by what
    backend, at what working resolution, and where each view's feature is sampled ("centre": the projection of the
    Gaussian's centre, the map point; "argmax": the paper's pixel j*; module docstring)."""

    extractor: str = field(default=DEFAULT_EXTRACTOR, metadata={
        "help": "feature extractor (gsff_plugin.features)", "choices": available_extractors})
    sample_at: str = field(default="auto", metadata={
        "help": "where each view's feature is sampled: the projected Gaussian centre, the paper's argmax pixel, "
                "or auto (centre with extractors that have dense descriptors, such as DISK, else argmax)",
        "choices": ("auto", *SAMPLE_AT)})
    precision: str = field(default="auto", metadata={
        "help": "extractor arithmetic: float32, bfloat16, or auto (bfloat16 where the extractor offers it on a "
                "CPU with AMX, DISK; else float32)",
        "choices": PRECISIONS})
    feature_backend: str = field(default="torch", metadata={"help": BACKEND_HELP, "choices": BACKENDS})
    max_size: int = field(default=640, metadata={"help": "longest image edge of the working resolution, px"})

    def __post_init__(self) -> None:
        if not isinstance(self.extractor, str) or not self.extractor:
            raise InvalidConfigError(f"extractor = {self.extractor!r} must be a non-empty name")
        check_choice(self, "sample_at", ("auto", *SAMPLE_AT))
        check_choice(self, "precision", PRECISIONS)
        check_choice(self, "feature_backend", BACKENDS)
        check_integers(self, {"max_size": 1})
        if self.max_size < MIN_MAX_SIZE:
            raise InvalidConfigError(
                f"max_size = {self.max_size} px is too small to rasterize and describe the views; use at least "
                f"{MIN_MAX_SIZE} (the default is 640)"
            )



def softmax_weights(weight_sets: WeightSets) -> torch.Tensor:
    """(E,) float32: each entry's weight softmax-normalised within its Gaussian's W_n."""
    rows = weight_sets.rows()
    weights = weight_sets.weights.float()
    row_max = torch.full((len(weight_sets),), -torch.inf, device=weights.device)
    row_max.scatter_reduce_(0, rows, weights, reduce="amax")
    exp = torch.exp(weights - row_max[rows])
    return exp / torch.zeros_like(row_max).index_add_(0, rows, exp)[rows]


@dataclass
class DescriptorSums:
    """Partial sums of feature registration over a chunk of views (the map step of a distributed build).

    ``rows (R,) int64``, sorted: the Gaussians the chunk's views describe; ``sums (R, D) float32``: over those
    views, softmax coefficient (over the whole W_n) times L2-normalised feature. Chunks of disjoint views add
    (``merge_descriptor_sums``); the descriptors are the normalised totals (``finish_descriptors``).
    ``pairs (2K, D) float32`` (where asked, ``descriptor_sums``' ``pair_entries``): the L2-normalised features of
    those entries whose view is in the chunk, zero rows for the others.
    """

    rows: torch.Tensor
    sums: torch.Tensor
    pairs: torch.Tensor | None = None


def merge_descriptor_sums(parts: Sequence[DescriptorSums]) -> DescriptorSums:
    """The sums of the union of the parts' (disjoint) views, added in the parts' order."""
    parts = [part for part in parts if len(part.rows)] or list(parts[:1])
    if len(parts) == 1:
        return parts[0]
    rows = torch.unique(torch.cat([part.rows for part in parts]))
    sums = torch.zeros(len(rows), parts[0].sums.shape[1], dtype=parts[0].sums.dtype, device=rows.device)
    for part in parts:
        sums.index_add_(0, torch.searchsorted(rows, part.rows.to(rows.device)), part.sums.to(rows.device))
    pairs = None if parts[0].pairs is None else sum(part.pairs.to(rows.device) for part in parts)
    return DescriptorSums(rows=rows, sums=sums, pairs=pairs)


def finish_descriptors(total: DescriptorSums, num_gaussians: int, normalized: bool = True) -> torch.Tensor:
    """(M, D) float32 L2-normalised descriptors from the sums over all views (zero rows where no view saw one);
    ``normalized`` False: the (M, D) sums themselves."""
    descriptors = torch.zeros(num_gaussians, total.sums.shape[1], device=total.sums.device)
    descriptors[total.rows.to(descriptors.device)] = total.sums
    return F.normalize(descriptors, dim=1) if normalized else descriptors


def register_descriptors(
    weight_sets: WeightSets,
    describe_fn: DescribeFn,
    load_image_fn: LoadImageFn,
    views: Sequence[View],
    sample_at: str = "argmax",
    means: torch.Tensor | None = None,
    dense_fn: DenseFn | None = None,
    on_dense: DenseHook | None = None,
    normalized: bool = True,
    pairs: PairFeatures | None = None,
) -> torch.Tensor:
    """(M, D) float32 L2-normalised descriptors of the M Gaussians of ``weight_sets``.

    ``views``: the list whose positions the weight sets' view ids are; views that no entry uses are not
    loaded. ``sample_at`` "argmax" or "centre" (module docstring); "centre" needs ``means (M, 3)``, the
    Gaussians' world centres. With ``dense_fn`` each view's dense map is computed once, sampled
    (``features.sample_dense``, the same numbers as DISK's ``describe``) and handed to ``on_dense`` (the point
    refinement's window cache). ``normalized`` False returns the weighted sums before the final L2
    normalisation. ``pairs`` (``view_agreement.sample_pairs``): its ``features`` are set to the L2-normalised
    features of its entries. The result is on the weight sets' device.
    """
    total = descriptor_sums(weight_sets, describe_fn, load_image_fn, views, sample_at=sample_at, means=means,
                            dense_fn=dense_fn, on_dense=on_dense,
                            pair_entries=None if pairs is None else pairs.entries)
    if pairs is not None:
        pairs.features = total.pairs
    return finish_descriptors(total, len(weight_sets), normalized=normalized)


def descriptor_sums(
    weight_sets: WeightSets,
    describe_fn: DescribeFn,
    load_image_fn: LoadImageFn,
    views: Sequence[View],
    view_ids: Sequence[int] | None = None,
    sample_at: str = "argmax",
    means: torch.Tensor | None = None,
    dense_fn: DenseFn | None = None,
    on_dense: DenseHook | None = None,
    pair_entries: torch.Tensor | None = None,
) -> DescriptorSums:
    """The registration sums of the views ``view_ids`` (default all): ``register_descriptors``' map step.

    Arguments as ``register_descriptors``; the softmax coefficients come from the whole weight sets, so the
    sums of disjoint chunks add up to those of all views. ``pair_entries (2K,) int64``: weight-set entries whose
    features to keep (``DescriptorSums.pairs``). The result is on the weight sets' device.
    """
    if sample_at not in SAMPLE_AT:
        raise ValueError(f"register_descriptors: sample_at must be one of {SAMPLE_AT}, got {sample_at!r}")
    if sample_at == "centre" and (means is None or len(means) != len(weight_sets)):
        raise ValueError("register_descriptors: sample_at='centre' needs the (M, 3) means of the M Gaussians")
    if weight_sets.num_entries == 0:
        raise ValueError("register_descriptors: the weight sets have no entries; nothing to describe")
    device = weight_sets.device
    rows = weight_sets.rows()
    coefficients = softmax_weights(weight_sets)
    entry_views = weight_sets.view_ids.long()
    if int(entry_views.max()) >= len(views):
        raise ValueError(f"register_descriptors: view id {int(entry_views.max())} but only {len(views)} views given")
    wanted = torch.ones(len(views), dtype=torch.bool, device=device)
    if view_ids is not None:
        wanted[:] = False
        wanted[torch.as_tensor(list(view_ids), dtype=torch.int64, device=device)] = True
    chunk = wanted[entry_views].nonzero().squeeze(1)
    chunk_rows = torch.unique(rows[chunk])
    by_view = chunk[torch.argsort(entry_views[chunk], stable=True)]
    ends = torch.cumsum(torch.bincount(entry_views[chunk], minlength=len(views)), 0).tolist()
    used = [v for v in range(len(views)) if ends[v] > (ends[v - 1] if v else 0)]
    slots = None
    if pair_entries is not None:
        slots = torch.full((weight_sets.num_entries,), -1, dtype=torch.int64, device=device)
        slots[pair_entries.to(device)] = torch.arange(len(pair_entries), device=device)

    sums = pairs = torch.zeros(0, 0, device=device)
    for v in progress(used, desc="feature registration", total=len(used), unit="view"):
        view = views[v]
        entries = by_view[(ends[v - 1] if v else 0) : ends[v]]
        image = load_image_fn(view)
        if tuple(image.shape) != (3, view.height, view.width):
            raise InputFileError(
                f"{view.image_path}: image of shape {tuple(image.shape)}, expected (3, {view.height}, {view.width}) "
                "at the working resolution of the map; load it resized to the view's width and height"
            )
        if sample_at == "centre":
            points = project_to_view(means[rows[entries]].to(device), view)[0].float()
        else:
            pixels = weight_sets.pixels[entries].long()
            points = torch.stack([pixels % view.width, pixels // view.width], dim=1).float() + 0.5
        if dense_fn is None:
            sampled = describe_fn(image, points)
        else:
            dense = dense_fn(image)
            sampled = sample_dense(dense, points)
            if on_dense is not None:
                on_dense(v, dense)
        features = F.normalize(sampled.to(device, torch.float32), dim=1)
        if not sums.numel():
            sums = torch.zeros(len(chunk_rows), features.shape[1], device=device)
            pairs = torch.zeros(0 if slots is None else len(pair_entries), features.shape[1], device=device)
        sums.index_add_(0, torch.searchsorted(chunk_rows, rows[entries]), coefficients[entries, None] * features)
        if slots is not None:
            slot = slots[entries]
            pairs[slot[slot >= 0]] = features[slot >= 0]
    return DescriptorSums(rows=chunk_rows, sums=sums, pairs=None if slots is None else pairs)
