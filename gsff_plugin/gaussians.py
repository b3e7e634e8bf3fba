"""The 3D Gaussian model the method works on: a dataclass of torch tensors.

Conventions (those of the Inria 3DGS PLY layout):
- ``means (N,3)``: centres in world units (the COLMAP frame).
- ``quats (N,4)``: rotations as quaternions w, x, y, z; not necessarily unit (normalised where used).
- ``log_scales (N,3)``: natural log of the standard deviations along the rotated axes.
- ``opacity_logits (N,)``: opacity before the sigmoid.
- ``sh (N,K,3)``: spherical-harmonics colour coefficients, K = 1, 4, 9 or 16 (degree 0-3), coefficient-major:
  ``sh[:, 0]`` is the DC term (``f_dc_*`` in a PLY).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from .errors import InvalidGaussiansError

SH_C0 = 0.28209479177387814
"""The degree-0 spherical harmonic Y_0^0; colour = SH_C0 * dc + 0.5 (Inria 3DGS)."""

VALID_SH_SIZES = (1, 4, 9, 16)


@dataclass
class Gaussians:
    """N Gaussians; every field has N rows (see the module docstring for units and conventions)."""

    means: torch.Tensor
    quats: torch.Tensor
    log_scales: torch.Tensor
    opacity_logits: torch.Tensor
    sh: torch.Tensor

    def __len__(self) -> int:
        return int(self.means.shape[0])

    @property
    def device(self) -> torch.device:
        return self.means.device

    @property
    def sh_degree(self) -> int:
        return int(round(self.sh.shape[1] ** 0.5)) - 1

    @property
    def scales(self) -> torch.Tensor:
        """(N,3) standard deviations along the Gaussian's own axes."""
        return torch.exp(self.log_scales)

    @property
    def opacities(self) -> torch.Tensor:
        """(N,) opacities in (0, 1)."""
        return torch.sigmoid(self.opacity_logits)

    @property
    def rotations(self) -> torch.Tensor:
        """(N,3,3) rotation matrices from the normalised quaternions (columns are the Gaussian's axes)."""
        return quaternion_to_matrix(self.quats)

    @property
    def covariances(self) -> torch.Tensor:
        """(N,3,3) world covariances R S S^T R^T."""
        rs = self.rotations * self.scales[:, None, :]
        return rs @ rs.transpose(1, 2)

    @property
    def rgb(self) -> torch.Tensor:
        """(N,3) view-independent colour from the DC term, clamped to [0, 1]."""
        return (SH_C0 * self.sh[:, 0] + 0.5).clamp(0.0, 1.0)

    def to(self, device: torch.device | str) -> Gaussians:
        return Gaussians(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def __getitem__(self, index: torch.Tensor | slice) -> Gaussians:
        """Rows selected by a boolean mask, an index tensor or a slice."""
        return Gaussians(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    @staticmethod
    def cat(parts: list[Gaussians]) -> Gaussians:
        """Concatenate sets with the same SH size, in order."""
        if not parts:
            raise InvalidGaussiansError("Gaussians.cat needs at least one set")
        sizes = {p.sh.shape[1] for p in parts}
        if len(sizes) != 1:
            raise InvalidGaussiansError(f"Gaussians.cat: SH sizes differ between sets: {sorted(sizes)}")
        return Gaussians(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(Gaussians)})

    def validate(self, source: str = "Gaussians") -> Gaussians:
        """Raise InvalidGaussiansError naming the field and the count of bad rows; return self if valid.

        ``source`` (e.g. a file path) is put at the start of every message.
        """
        n = len(self)
        expected = {
            "means": (n, 3),
            "quats": (n, 4),
            "log_scales": (n, 3),
            "opacity_logits": (n,),
        }
        for name, shape in expected.items():
            value = getattr(self, name)
            if tuple(value.shape) != shape:
                raise InvalidGaussiansError(
                    f"{source}: field '{name}' has shape {tuple(value.shape)}, expected {shape} "
                    f"(all fields need the {n} rows of 'means')"
                )
        if (
            self.sh.ndim != 3
            or self.sh.shape[0] != n
            or self.sh.shape[2] != 3
            or self.sh.shape[1] not in VALID_SH_SIZES
        ):
            raise InvalidGaussiansError(
                f"{source}: field 'sh' has shape {tuple(self.sh.shape)}, "
                f"expected ({n}, K, 3) with K in {VALID_SH_SIZES}"
            )
        for f in fields(self):
            value = getattr(self, f.name)
            if not value.is_floating_point():
                raise InvalidGaussiansError(
                    f"{source}: field '{f.name}' has dtype {value.dtype}, expected floating point"
                )
            bad_rows = ~torch.isfinite(value.reshape(n, -1)).all(dim=1)
            if bool(bad_rows.any()):
                raise InvalidGaussiansError(
                    f"{source}: field '{f.name}' has non-finite values (NaN or inf) "
                    f"in {int(bad_rows.sum())} of {n} rows"
                )
        zero_quats = self.quats.norm(dim=1) == 0
        if bool(zero_quats.any()):
            raise InvalidGaussiansError(
                f"{source}: field 'quats' has {int(zero_quats.sum())} zero quaternions of {n} rows"
            )
        return self


def quaternion_to_matrix(quats: torch.Tensor) -> torch.Tensor:
    """(N,4) quaternions w, x, y, z (any non-zero norm) to (N,3,3) rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(rotations: torch.Tensor) -> torch.Tensor:
    """(N,3,3) rotation matrices to (N,4) unit quaternions w, x, y, z with w >= 0."""
    m = rotations
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Four candidate forms; take for each row the one with the largest, best-conditioned denominator.
    candidates = torch.stack(
        [
            torch.stack(
                [1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
            ),
            torch.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                    m[..., 1, 2] + m[..., 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
                ],
                -1,
            ),
        ],
        dim=-2,
    )
    diag = torch.stack(
        [
            1 + trace,
            1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
            1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
        ],
        -1,
    )
    best = diag.argmax(dim=-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)
