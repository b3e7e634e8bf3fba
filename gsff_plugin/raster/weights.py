"""Per-view maximum composition weights (the paper's w~(g_n, I_i) and its argmax pixel j*).

For each Gaussian, the maximum over the view's pixels of its compositing weight ``w = alpha T`` (Inria 3DGS
semantics, see ``torch_backend``), kept only when it is >= tau, with the pixel where it occurs (ties to the
smallest flat index ``y * width + x``). A tile stops once all its pixels have T < tau; Inria's per-pixel stop
at T < 1e-4 is kept too; it only drops weights < 0.0099 (it fires when ``T (1 - alpha) < 1e-4`` with
``1 - alpha >= 0.01``, so ``T < 0.01``), so for any tau >= 0.0099 the hits are those of the loop without it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import torch

from ..errors import InvalidConfigError
from ..gaussians import Gaussians
from .projection import Shapes, project
from .tiles import build_tile_lists, tile_pixels
from .torch_backend import composite, unpack_keys

DEFAULT_BUDGET = 1 << 20
"""Gaussian-pixel elements per compositing step (4 MB per float32 temporary)."""
TORCH_BLOCK = 4
"""Block edge (pixels) of the torch backend's lists: short lists where Gaussians are a few pixels wide."""
BACKENDS = ("auto", "torch", "triton")


@dataclass
class ViewHits:
    """The Gaussians of one view with max weight >= tau: ``gaussian_ids (M,)`` int64 ascending (indices into
    the Gaussians), ``weights (M,)`` float32, ``pixels (M,)`` int64 ``y * width + x``; on the Gaussians'
    device. ``stats``: the work done (``backend``, ``box_pairs`` of Inria's 16x16 lists, ``pairs`` and
    ``blocks`` of the backend's lists, Gaussian-pixel ``elements`` evaluated)."""

    gaussian_ids: torch.Tensor
    weights: torch.Tensor
    pixels: torch.Tensor
    stats: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.gaussian_ids.shape[0])


def view_max_weights(gaussians: Gaussians, K, cam_from_world, width: int, height: int, tau: float = 0.1,
                     backend: str = "auto", budget: int = DEFAULT_BUDGET, shapes: Shapes | None = None) -> ViewHits:
    """Max composition weight >= ``tau`` per Gaussian in one view (module docstring).

    ``K (3,3)`` COLMAP-convention intrinsics and ``cam_from_world (4,4)`` world-to-camera, numpy or torch;
    ``backend``: "torch", "triton" (CUDA tensors, or CPU under ``TRITON_INTERPRET=1``) or "auto" (Triton for
    CUDA tensors when it imports); ``budget``: elements per compositing step (bounds memory); ``shapes``:
    ``projection.gaussian_shapes(gaussians)``, kept across the views of a pass (the same hits, faster).
    """
    if not 0.0 < tau <= 1.0:
        raise InvalidConfigError(f"tau = {tau}: the weight threshold must be in (0, 1]")
    if budget < 1:
        raise InvalidConfigError(f"budget = {budget}: elements per step must be >= 1")
    chosen = resolve_backend(backend, gaussians.device)
    projected = project(gaussians, K, cam_from_world, width, height, shapes)
    opacities = gaussians.opacities.to(torch.float32)
    device = gaussians.device
    if chosen == "triton":
        from .triton_backend import TRITON_BLOCK, max_weight_keys

        lists = build_tile_lists(projected, opacities, width, height, budget, TRITON_BLOCK)
        best = max_weight_keys(lists, projected.means2d, projected.conics, opacities, width, height, tau)
        elements = None
    else:
        lists = build_tile_lists(projected, opacities, width, height, budget, TORCH_BLOCK)
        pixels = tile_pixels(width, height, TORCH_BLOCK, device)
        result = composite(lists, projected.means2d, projected.conics, opacities, pixels, stop=tau,
                           budget=budget, tau=tau)
        best, elements = result.best, result.elements
    ids = torch.nonzero(best > 0).squeeze(1)
    weights, pixels = unpack_keys(best[ids])
    stats = {"backend": chosen, "box_pairs": lists.box_pairs, "pairs": int(lists.ids.numel()),
             "blocks": lists.offsets.numel() - 1, "elements": elements}
    return ViewHits(ids, weights, pixels, stats)


def resolve_backend(backend: str, device: torch.device) -> str:
    """The backend that ``backend`` means for tensors on ``device`` ("torch" or "triton")."""
    if backend not in BACKENDS:
        raise InvalidConfigError(f"backend = {backend!r}: expected one of {BACKENDS}")
    if backend == "torch":
        return "torch"
    interpreted = os.environ.get("TRITON_INTERPRET") == "1"
    if backend == "auto":
        return "triton" if device.type == "cuda" and triton_available() else "torch"
    if not triton_available():
        raise InvalidConfigError("backend = 'triton': triton is not installed (pip install triton) ")
    if device.type != "cuda" and not interpreted:
        raise InvalidConfigError(
            "backend = 'triton' needs CUDA tensors, or TRITON_INTERPRET=1 set before importing gsff_plugin "
            "for CPU tensors; use backend='torch' or 'auto'"
        )
    return "triton"


def triton_available() -> bool:
    try:
        import triton  # noqa: F401
    except ImportError:
        return False
    return True
