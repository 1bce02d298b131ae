"""Voxel-grid specification: the one place that maps metres to voxel indices.

Convention (DESIGN.md): voxel ``(i, j, k)`` covers ``[lower + v*i, lower + v*(i+1))`` on each axis
and has its centre at ``lower + v*(i + 0.5)``. The grid box is ``[lower, upper]``. There is no
``align_corners`` anywhere: the outer box faces are voxel faces, not voxel centres.
"""
from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["VoxelGrid", "float32_geometry"]


def float32_geometry(fn):
    """Decorator: ``fn`` runs with every active autocast region switched off, so camera geometry
    (projections, frustum points, voxel indices) stays float32 inside a bfloat16/float16 forward: a
    point 45 m away holds only about 0.25 m of precision in bfloat16. Outside autocast it changes nothing."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with contextlib.ExitStack() as stack:
            for device in ("cpu", "cuda"):
                if torch.is_autocast_enabled(device):
                    stack.enter_context(torch.autocast(device, enabled=False))
            return fn(*args, **kwargs)

    return wrapper


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel grid in the ego frame (x forward, y left, z up; metres).

    Attributes:
        lower: (x, y, z) of the box's lower corner, metres.
        upper: (x, y, z) of the box's upper corner, metres.
        voxel_size: edge length per axis, metres. ``(upper - lower) / voxel_size`` must be whole.
    """

    lower: tuple[float, float, float] = (-40.0, -40.0, -1.0)
    upper: tuple[float, float, float] = (40.0, 40.0, 5.4)
    voxel_size: tuple[float, float, float] = (0.4, 0.4, 0.4)

    def __post_init__(self) -> None:
        for name in ("lower", "upper", "voxel_size"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 3:
                raise ValueError(f"VoxelGrid.{name} must have 3 entries (x, y, z), got {value}")
            object.__setattr__(self, name, value)
        for a in range(3):
            if self.voxel_size[a] <= 0:
                raise ValueError(f"VoxelGrid.voxel_size must be positive, got {self.voxel_size}")
            extent = self.upper[a] - self.lower[a]
            if extent <= 0:
                raise ValueError(f"VoxelGrid: upper {self.upper} must exceed lower {self.lower}")
            n = extent / self.voxel_size[a]
            if abs(n - round(n)) > 1e-6 * max(1.0, n):
                raise ValueError(
                    f"VoxelGrid: extent {extent:g} m on axis {'xyz'[a]} is not a whole number of "
                    f"{self.voxel_size[a]:g} m voxels"
                )

    @classmethod
    def occ3d(cls) -> "VoxelGrid":
        """The Occ3D-nuScenes grid: 200 x 200 x 16 voxels of 0.4 m."""
        return cls()

    @classmethod
    def from_shape(
        cls,
        shape: tuple[int, int, int],
        lower: tuple[float, float, float],
        voxel_size: float | tuple[float, float, float],
    ) -> "VoxelGrid":
        """A grid of ``shape`` voxels starting at ``lower``."""
        vs = (float(voxel_size),) * 3 if isinstance(voxel_size, (int, float)) else tuple(voxel_size)
        upper = tuple(lo + n * v for lo, n, v in zip(lower, shape, vs))
        return cls(tuple(lower), upper, vs)  # type: ignore[arg-type]

    @property
    def shape(self) -> tuple[int, int, int]:
        """(X, Y, Z) voxel counts."""
        return tuple(
            int(round((self.upper[a] - self.lower[a]) / self.voxel_size[a])) for a in range(3)
        )  # type: ignore[return-value]

    @property
    def num_voxels(self) -> int:
        x, y, z = self.shape
        return x * y * z

    def lower_tensor(self, device=None, dtype=torch.float32) -> Tensor:
        """(3,) lower corner."""
        return torch.tensor(self.lower, device=device, dtype=dtype)

    def upper_tensor(self, device=None, dtype=torch.float32) -> Tensor:
        """(3,) upper corner."""
        return torch.tensor(self.upper, device=device, dtype=dtype)

    def size_tensor(self, device=None, dtype=torch.float32) -> Tensor:
        """(3,) voxel size."""
        return torch.tensor(self.voxel_size, device=device, dtype=dtype)

    def centers(self, device=None, dtype=torch.float32) -> Tensor:
        """(X, Y, Z, 3) voxel centres in metres."""
        axes = [
            self.lower[a] + self.voxel_size[a] * (torch.arange(n, device=device, dtype=dtype) + 0.5)
            for a, n in enumerate(self.shape)
        ]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)

    def continuous_index(self, points: Tensor) -> Tensor:
        """(..., 3) metres -> (..., 3) continuous voxel coordinates; voxel i spans [i, i+1)."""
        lo = self.lower_tensor(points.device, points.dtype)
        vs = self.size_tensor(points.device, points.dtype)
        return (points - lo) / vs

    def voxel_index(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Integer voxel index of points.

        Args:
            points: (..., 3) metres, ego frame.
        Returns:
            index: (..., 3) int64, clamped into the grid.
            inside: (..., ) bool, whether the point lies in the grid box.
        """
        c = torch.floor(self.continuous_index(points)).long()
        shape = torch.tensor(self.shape, device=points.device)
        inside = ((c >= 0) & (c < shape)).all(dim=-1)
        return torch.minimum(torch.clamp(c, min=0), shape - 1), inside

    def flat_index(self, index: Tensor) -> Tensor:
        """(..., 3) int voxel index -> (...,) flat index into a C-contiguous (X, Y, Z) array."""
        _, ny, nz = self.shape
        return (index[..., 0] * ny + index[..., 1]) * nz + index[..., 2]
