"""Samples along rays through a voxel grid, in packed (nerfacc-style) layout.

Both samplers return :class:`RaySamples`: S samples of R rays, stored ray after ray. Each sample is
an interval ``[t_start, t_end)`` along its ray and one row of a lookup table with K coefficients
that give its density and semantics. Samplers depend only on geometry, never on the volume, so they
run without gradient, and the teacher and the student can share them.

- :func:`traverse_voxels` is exact: one sample per voxel a ray crosses, the interval being the
  ray's chord through that voxel. Lookup ``"voxel"``: the row is the voxel, K = 1. With
  piecewise-constant density the rendering integral over these intervals is exact.
- :func:`sample_fixed` is the authors' public code (``NeRFDecoderHead.sample_ray``): the same N
  point samples on every ray, ``t_k = k * step`` in z-depth for k = 0..N-1, those outside the box kept
  with zero density, and the optical-depth interval ``step`` for every sample.
- :func:`sample_uniform` is the paper's Alg. 1: a sample at the midpoint of every ``step_size``
  metres inside the grid box. Trilinear lookup between voxel centres, zero outside the grid (as
  ``grid_sample(align_corners=False, padding_mode="zeros")``), through the dual grid: the row is
  the cell of 8 voxel centres around the sample, K = 8 corner coefficients. ``"nearest"`` looks up
  the voxel that holds the sample (K = 1).

Lookup tables (built by :mod:`radocc.ops.render`):
    ``"voxel"``: rows b * X*Y*Z + flat(i, j, k), K = 1.
    ``"dual"``: rows b * (X+1)(Y+1)(Z+1) + flat(qx, qy, qz) of the zero-padded grid's cells, whose
    corner (dx, dy, dz) (k = 4 dx + 2 dy + dz) is voxel (qx - 1 + dx, qy - 1 + dy, qz - 1 + dz).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from radocc.ops.grid import VoxelGrid
from radocc.ops.rays import Rays, ray_aabb_intersect

__all__ = ["RaySamples", "sample_uniform", "sample_fixed", "traverse_voxels", "SAMPLERS", "dual_shape",
           "authors_num_samples", "authors_step"]

SAMPLERS = ("voxel", "uniform", "fixed")


def dual_shape(grid: VoxelGrid) -> tuple[int, int, int]:
    """Shape of the dual grid: cells between the centres of the zero-padded voxel grid."""
    x, y, z = grid.shape
    return x + 1, y + 1, z + 1


@dataclass
class RaySamples:
    """S packed samples of R rays.

    Attributes:
        ray_indices: (S,) int64, the ray of each sample, non-decreasing.
        t_starts, t_ends: (S,) float, the sample's interval along its ray (metres).
        t_points: (S,) float, where density is evaluated (the interval's midpoint).
        index: (S,) int64, row of the lookup table (batch offset included).
        coef: (S, K) float, coefficient of each of the row's K entries.
        lookup: ``"voxel"`` (K = 1) or ``"dual"`` (K = 8); see the module docstring.
        ray_offsets: (R,) int64, index of each ray's first sample; ray_counts: (R,) int64.
        exact: True when density is constant over each interval (voxel traversal), so the
            renderer integrates depth exactly; False for point samples (Alg. 1).
    """

    ray_indices: Tensor
    t_starts: Tensor
    t_ends: Tensor
    t_points: Tensor
    index: Tensor
    coef: Tensor
    lookup: str
    ray_offsets: Tensor
    ray_counts: Tensor
    exact: bool

    @property
    def num_rays(self) -> int:
        return self.ray_offsets.shape[0]

    @property
    def num_samples(self) -> int:
        return self.ray_indices.shape[0]

    def select(self, keep: Tensor) -> "RaySamples":
        """The samples where ``keep`` (S,) bool is True, still packed ray after ray."""
        counts = torch.bincount(self.ray_indices[keep], minlength=self.num_rays)
        return RaySamples(
            self.ray_indices[keep], self.t_starts[keep], self.t_ends[keep], self.t_points[keep],
            self.index[keep], self.coef[keep], self.lookup, ray_starts(counts),
            counts, self.exact,
        )

    def position_in_ray(self) -> Tensor:
        """(S,) int64 index of each sample within its ray (0 for the first)."""
        return torch.arange(self.num_samples, device=self.ray_indices.device) - self.ray_offsets[
            self.ray_indices
        ]


def ray_starts(counts: Tensor) -> Tensor:
    """Per-ray sample counts (R,) -> where each ray's samples begin in the packed order (R,): the
    exclusive prefix sum."""
    return torch.cumsum(counts, 0) - counts


def _pack(counts: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-ray counts (R,) -> ray_indices (S,), offsets (R,), position within ray (S,)."""
    offsets = ray_starts(counts)
    ray_indices = torch.repeat_interleave(torch.arange(counts.numel(), device=counts.device), counts)
    pos = torch.arange(ray_indices.numel(), device=counts.device) - offsets[ray_indices]
    return ray_indices, offsets, pos


def _dual_lookup(points: Tensor, grid: VoxelGrid) -> tuple[Tensor, Tensor]:
    """(S, 3) metres -> dual-cell flat index (S,) and the 8 trilinear coefficients (S, 8)."""
    c = grid.continuous_index(points) - 0.5  # voxel-centre coordinates
    i0 = torch.floor(c)
    f = c - i0
    q = (i0.long() + 1).clamp(min=0)
    qx, qy, qz = dual_shape(grid)
    q = torch.minimum(q, torch.tensor([qx - 1, qy - 1, qz - 1], device=points.device))
    flat = (q[:, 0] * qy + q[:, 1]) * qz + q[:, 2]
    fx, fy, fz = f.unbind(-1)
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    xy = (gx * gy, gx * fy, fx * gy, fx * fy)
    coef = torch.stack([p * z for p in xy for z in (gz, fz)], dim=1)
    return flat, coef


@torch.no_grad()
def sample_uniform(
    rays: Rays,
    grid: VoxelGrid,
    step_size: float = 0.2,
    near: float = 0.0,
    far: float = math.inf,
    interpolation: str = "trilinear",
) -> RaySamples:
    """Alg. 1 samples: the midpoints ``(k + 0.5) * step_size`` that lie inside the grid box.

    Args:
        rays: R rays (origins, unit directions, batch index).
        grid: the voxel grid the volumes live on.
        step_size: metres between samples.
        near, far: distance limits along each ray.
        interpolation: ``"trilinear"`` (dual lookup, K = 8) or ``"nearest"`` (voxel lookup, K = 1).
    Returns:
        RaySamples with ``exact=False``.
    """
    if step_size <= 0:
        raise ValueError(f"step_size must be positive, got {step_size}")
    if interpolation not in ("trilinear", "nearest"):
        raise ValueError(f"interpolation must be 'trilinear' or 'nearest', got {interpolation!r}")
    t_near, t_far, hit = ray_aabb_intersect(rays.origins, rays.directions, grid, near, far)
    k_lo = torch.ceil(t_near / step_size - 0.5)
    k_hi = torch.ceil(t_far / step_size - 0.5)  # exclusive
    counts = torch.where(hit, (k_hi - k_lo).clamp(min=0), torch.zeros_like(k_lo)).long()
    ray_indices, offsets, pos = _pack(counts)
    t_starts = (torch.index_select(k_lo, 0, ray_indices) + pos) * step_size
    t_ends = t_starts + step_size
    t_points = t_starts + 0.5 * step_size
    points = torch.index_select(rays.origins, 0, ray_indices) + t_points[:, None] * torch.index_select(
        rays.directions, 0, ray_indices
    )
    batch = torch.index_select(rays.batch, 0, ray_indices)
    if interpolation == "trilinear":
        flat, coef = _dual_lookup(points, grid)
        qx, qy, qz = dual_shape(grid)
        index, lookup = flat + batch * (qx * qy * qz), "dual"
    else:
        vi, inside = grid.voxel_index(points)
        index = grid.flat_index(vi) + batch * grid.num_voxels
        coef, lookup = inside.to(points.dtype)[:, None], "voxel"
    return RaySamples(ray_indices, t_starts, t_ends, t_points, index, coef, lookup, offsets, counts, False)


def authors_step(grid: VoxelGrid, stepsize: float = 0.5) -> float:
    """The authors' sample spacing in metres of z-depth: ``stepsize`` (voxel units; their config's
    depth-bin step, 0.5) times their voxel size, the cube root of the mean voxel volume (0.4 m on
    Occ3D, so 0.2 m)."""
    x, y, z = grid.shape
    vol = math.prod(u - l for u, l in zip(grid.upper, grid.lower)) / (x * y * z)
    return stepsize * vol ** (1.0 / 3.0)


def authors_num_samples(grid: VoxelGrid, stepsize: float = 0.5) -> int:
    """The authors' samples per ray: ``int(norm([X//2 + 1, Y//2 + 1, Z//2 + 1]) / stepsize) + 1``
    (287 on Occ3D's 200 x 200 x 16 at 0.5)."""
    x, y, z = grid.shape
    return int(math.sqrt((x // 2 + 1) ** 2 + (y // 2 + 1) ** 2 + (z // 2 + 1) ** 2) / stepsize) + 1


@torch.no_grad()
def sample_fixed(
    rays: Rays,
    grid: VoxelGrid,
    step_size: float,
    num_samples: int,
    depth_scale: Tensor | None = None,
    keep_outside: bool = True,
) -> RaySamples:
    """The authors' samples: every ray gets the same ``num_samples`` point samples.

    Sample k of ray r sits at ``t = k * step_size * depth_scale[r]`` metres along the unit ray, i.e.
    at z-depth ``k * step_size`` when ``depth_scale`` is 1 / cos(angle to the optical axis) (the
    authors march the unnormalised camera direction). Samples outside the grid box are kept with
    coefficient 0 (zero density and semantics, so weight 0), as the authors keep those bins; inside,
    density and semantics are trilinear between voxel centres (dual lookup, as :func:`sample_uniform`;
    the authors' ``align_corners=True`` half-voxel shift is not repeated, DESIGN.md). Every sample's
    interval is ``[t, t + step_size)``: its length is the authors' optical-depth interval (their
    ``alpha = 1 - exp(-sigma * step)`` whatever the ray's angle), not the spacing along the ray.

    Args:
        rays: R rays; grid: the voxel grid; step_size: metres of z-depth between samples (see
            :func:`authors_step`); num_samples: N (see :func:`authors_num_samples`).
        depth_scale: (R,) metres along the ray per metre of z-depth, or None (1: steps along the ray).
        keep_outside: True (the authors' layout): the samples outside the box are kept, with
            coefficient 0. False: they are left out. Their density is 0, so they change no weight,
            transmittance, escaped mass, depth or rendered semantics of the samples kept, and the
            authors' RDC counts them back in as weight-0 bins (``rdc_loss(..., num_bins=N)``). On
            the demo's LiDAR-pixel rays 57% of the samples lie outside the box.
    Returns:
        RaySamples, ``exact=False``, dual lookup: exactly N samples per ray (``ray_counts`` all N)
        with ``keep_outside``, else the ones inside the box, each ray's still in order of ``t``.
    """
    if step_size <= 0 or num_samples <= 0:
        raise ValueError(f"step_size and num_samples must be positive, got {step_size} and {num_samples}")
    r, dev, dt = len(rays), rays.origins.device, rays.origins.dtype
    scale = torch.ones(r, device=dev, dtype=dt) if depth_scale is None else depth_scale.to(dt)
    if scale.shape != (r,):
        raise ValueError(f"depth_scale must be (R,) = ({r},), got {tuple(scale.shape)}")
    if keep_outside:
        k = torch.arange(num_samples, device=dev, dtype=dt)[None, :].expand(r, -1).reshape(-1)
        ray_indices = torch.arange(r, device=dev).repeat_interleave(num_samples)
    else:
        # only the k whose sample can lie in the box: the box's chord [t_near, t_far] in sample units, one
        # sample of margin on each side for rounding; the exact test below decides, as on all N
        t_near, t_far, _ = ray_aabb_intersect(rays.origins, rays.directions, grid)
        unit = step_size * scale
        k_lo = (torch.floor(t_near / unit) - 1).clamp(0, num_samples)
        k_hi = (torch.ceil(t_far / unit) + 1).clamp(-1, num_samples - 1)
        ray_indices, _, pos = _pack((k_hi - k_lo + 1).clamp(min=0).long())
        k = torch.index_select(k_lo, 0, ray_indices) + pos.to(dt)
    t = k * step_size * torch.index_select(scale, 0, ray_indices)
    points = torch.index_select(rays.origins, 0, ray_indices) + t[:, None] * torch.index_select(rays.directions, 0, ray_indices)
    lo, hi = grid.lower_tensor(dev, dt), grid.upper_tensor(dev, dt)
    inside = ((points >= lo) & (points <= hi)).all(dim=1)
    if keep_outside:
        counts = torch.full((r,), num_samples, device=dev, dtype=torch.long)
        offsets = torch.arange(r, device=dev) * num_samples
    else:  # the lookups only for the samples kept
        keep = torch.nonzero(inside).squeeze(1)
        ray_indices, t, points = ray_indices[keep], t[keep], points[keep]
        counts = torch.bincount(ray_indices, minlength=r)
        offsets = ray_starts(counts)
    flat, coef = _dual_lookup(points, grid)
    qx, qy, qz = dual_shape(grid)
    index = flat + torch.index_select(rays.batch, 0, ray_indices) * (qx * qy * qz)
    if keep_outside:
        coef = coef * inside[:, None].to(coef.dtype)
    return RaySamples(ray_indices, t, t + step_size, t, index, coef, "dual", offsets, counts, False)


@torch.no_grad()
def traverse_voxels(
    rays: Rays,
    grid: VoxelGrid,
    near: float = 0.0,
    far: float | Tensor = math.inf,
    chunk: int = 16384,
) -> RaySamples:
    """Exact traversal: one sample per voxel each ray crosses, in order.

    The interval boundaries are the ray's entry into the box, every crossing of a voxel face
    plane between entry and exit (only the planes the ray can reach are generated, so the work
    per ray is its own number of crossings, not the grid's), and the exit (within [near, far]).
    Zero-length intervals (a ray through an edge or corner) are dropped.

    Args:
        rays: R rays; grid: the voxel grid; chunk: rays per pass (bounds temporary memory).
        near, far: distance limits; ``far`` may be an (R,) tensor, one limit per ray.
    Returns:
        RaySamples with voxel lookup (K = 1) and ``exact=True``.
    """
    dev, dt = rays.origins.device, rays.origins.dtype
    lo = grid.lower_tensor(dev, dt)
    vs = grid.size_tensor(dev, dt)
    nxyz = torch.tensor(grid.shape, device=dev)
    starts, ends, rids, flats = [], [], [], []
    for c0 in range(0, len(rays), chunk):
        o = rays.origins[c0 : c0 + chunk]
        d = rays.directions[c0 : c0 + chunk]
        far_c = far[c0 : c0 + chunk] if isinstance(far, Tensor) else far
        t_near, t_far, hit = ray_aabb_intersect(o, d, grid, near, far_c)
        t_far = torch.where(hit, t_far, t_near)
        c_in = (o + t_near[:, None] * d - lo) / vs  # continuous voxel coordinates at entry/exit
        c_out = (o + t_far[:, None] * d - lo) / vs
        cand = [t_near[:, None], t_far[:, None]]
        for a in range(3):
            # Face planes strictly between entry and exit, walked in the ray's direction. Crossing j of a
            # padded row lies beyond the exit for j >= n, so the clamp below makes it (and the crossings
            # of an axis the ray does not move along) a zero-length interval, dropped with the others.
            pos, neg = d[:, a] > 0, d[:, a] < 0
            first = torch.where(pos, torch.floor(c_in[:, a]) + 1, torch.ceil(c_in[:, a]) - 1)
            last = torch.where(pos, torch.ceil(c_out[:, a]) - 1, torch.floor(c_out[:, a]) + 1)
            n = torch.where(pos, last - first + 1, first - last + 1)
            n = torch.where((pos | neg) & hit, n, torch.zeros_like(n))
            width = int(n.max().item()) if n.numel() else 0
            if width <= 0:
                continue
            j = torch.arange(width, device=dev, dtype=dt)
            step = torch.where(pos, 1.0, -1.0).to(dt)
            k = first[:, None] + j[None, :] * step[:, None]
            da = torch.where(d[:, a] == 0, torch.ones_like(d[:, a]), d[:, a])
            t = (lo[a] + k * vs[a] - o[:, a : a + 1]) / da[:, None]
            if not bool((pos | neg).all()):
                t = torch.where((pos | neg)[:, None], t, torch.full_like(t, torch.inf))
            cand.append(t)
            del k, t
        tc = torch.cat(cand, dim=1)
        del cand
        tc = torch.clamp_(torch.clamp_(tc, min=t_near[:, None]), max=t_far[:, None])
        tc = torch.sort(tc, dim=1).values
        w = tc.shape[1]
        q = torch.nonzero((tc[:, 1:] > tc[:, :-1]).reshape(-1)).squeeze(1)  # over (R, W - 1): interval j of ray r
        r = torch.div(q, w - 1, rounding_mode="floor")
        flat_tc = tc.view(-1)
        p = q + r  # position of the interval's start in (R, W)
        t0, t1 = torch.index_select(flat_tc, 0, p), torch.index_select(flat_tc, 0, p + 1)
        del tc, flat_tc, q, p
        # the voxel of each interval: the one holding its midpoint (per axis, so no (S, 3) int64 array)
        tm = 0.5 * (t0 + t1)
        od = torch.index_select(torch.cat([o, d], dim=1), 0, r)  # (S, 6): each sample's ray
        fl = torch.zeros_like(r)
        for a in range(3):
            ca = torch.floor((od[:, a] + tm * od[:, 3 + a] - lo[a]) / vs[a]).long().clamp_(0, int(nxyz[a]) - 1)
            fl = fl * int(nxyz[a]) + ca
        del od
        starts.append(t0)
        ends.append(t1)
        rids.append(r + c0)
        flats.append(fl)
    t_starts = torch.cat(starts) if starts else torch.zeros(0, device=dev, dtype=dt)
    t_ends = torch.cat(ends) if ends else torch.zeros(0, device=dev, dtype=dt)
    ray_indices = torch.cat(rids) if rids else torch.zeros(0, device=dev, dtype=torch.long)
    flat = torch.cat(flats) if flats else torch.zeros(0, device=dev, dtype=torch.long)
    del starts, ends, rids, flats
    counts = torch.bincount(ray_indices, minlength=len(rays))
    offsets = ray_starts(counts)
    t_points = 0.5 * (t_starts + t_ends)
    index = flat.add_(torch.index_select(rays.batch, 0, ray_indices) * grid.num_voxels)
    coef = torch.ones_like(t_starts)[:, None]
    return RaySamples(ray_indices, t_starts, t_ends, t_points, index, coef, "voxel", offsets, counts, True)
