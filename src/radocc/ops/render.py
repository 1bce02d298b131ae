"""Differentiable volume rendering of occupancy volumes (paper Eq. 1-3, Alg. 1; DESIGN.md).

For the samples of a ray with optical depths tau_i = sigma_i * delta_i:

    T_i = exp(-sum_{j<i} tau_j)        (Eq. 1 with the sign typo fixed)
    alpha_i = 1 - exp(-tau_i),  w_i = T_i * alpha_i,  escaped = T_{N+1} = prod_i (1 - alpha_i)
    depth = sum_i w_i d_i,      semantics = sum_i w_i s_i

For point samples (``uniform``) d_i is the sample point. For exact traversal (``voxel``) density is
constant over each interval [t0, t0 + delta) and d_i is the exact expected termination distance
within it, so depth is the exact integral: w_i d_i = w_i t0 + T_i delta h(tau_i) with
h(x) = (1 - e^-x) / x - e^-x. A hard surface then renders at its face, not half a voxel behind it.

Semantics are accumulated by :func:`accumulate_along_rays`: forward through ``embedding_bag``
(per-sample weights, sum mode), backward recomputed in chunks, so the (samples x K x C) tensor of
looked-up logits is never held whole, forward or backward.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from radocc.ops.grid import VoxelGrid
from radocc.ops.rays import Rays
from radocc.ops.samplers import (
    SAMPLERS,
    RaySamples,
    authors_num_samples,
    authors_step,
    sample_fixed,
    sample_uniform,
    traverse_voxels,
)

__all__ = [
    "RenderOutput",
    "render_weight_from_density",
    "accumulate_along_rays",
    "sample_density",
    "lookup_table",
    "packed_to_padded",
    "render_samples",
    "render_volume",
    "VolumeRenderer",
]


@dataclass
class RenderOutput:
    """What :func:`render_volume` returns for R rays with S samples in all.

    Attributes:
        depth: (R,) rendered distance along the ray (metres; not z-depth).
        semantics: (R, C) rendered semantic logits, or None when no semantics were given.
        weights: (S,) w_i, packed like ``samples``.
        transmittance: (S,) T_i.
        escaped: (R,) T_{N+1}, the mass that leaves the box; weights of a ray plus escaped = 1.
        samples: the :class:`RaySamples` (ray_indices, t_starts, t_ends, ...).
    """

    depth: Tensor
    semantics: Tensor | None
    weights: Tensor
    transmittance: Tensor
    escaped: Tensor
    samples: RaySamples

    @property
    def opacity(self) -> Tensor:
        """(R,) accumulated opacity, 1 - escaped."""
        return 1.0 - self.escaped


def packed_to_padded(
    values: Tensor, ray_indices: Tensor, num_rays: int, fill: float = 0.0, width: int | None = None
) -> tuple[Tensor, Tensor]:
    """Packed per-sample values (S, ...) -> padded (R, N_max, ...) and a (R, N_max) bool mask.

    ``ray_indices`` must be non-decreasing (as every sampler here makes them).
    """
    s = ray_indices.shape[0]
    if s == 0:
        w = width or 1
        return values.new_full((num_rays, w) + values.shape[1:], fill), torch.zeros(
            num_rays, w, dtype=torch.bool, device=values.device
        )
    counts = torch.bincount(ray_indices, minlength=num_rays)
    offsets = torch.cumsum(counts, 0) - counts
    pos = torch.arange(s, device=values.device) - offsets[ray_indices]
    n = width if width is not None else max(int(counts.max().item()), 1)
    out = values.new_full((num_rays, n) + values.shape[1:], fill)
    out = out.index_put((ray_indices, pos), values)
    mask = torch.zeros(num_rays, n, dtype=torch.bool, device=values.device)
    mask[ray_indices, pos] = True
    return out, mask


def render_weight_from_density(
    t_starts: Tensor,
    t_ends: Tensor,
    sigmas: Tensor,
    ray_indices: Tensor,
    num_rays: int,
    ray_offsets: Tensor | None = None,
    ray_counts: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Weights of packed samples from their densities.

    Args:
        t_starts, t_ends: (S,) interval of each sample along its ray (delta = t_end - t_start).
        sigmas: (S,) density per metre, >= 0.
        ray_indices: (S,) int64, non-decreasing (samples stored ray after ray).
        num_rays: R.
        ray_offsets: (R,) index of each ray's first sample; ray_counts: (R,) samples per ray
            (both computed when None).
    Returns:
        weights: (S,) w_i = T_i (1 - exp(-sigma_i delta_i)); transmittance: (S,) T_i;
        escaped: (R,) T_{N+1} (1 for a ray with no samples).

    Transmittance below e^-60 and weights below 1e-30 are returned as 0 (no denormals).
    The per-ray exclusive sum of optical depth is one float64 cumulative sum over all samples
    minus its value at each ray's first sample, so no loop over rays and no padding is needed.
    """
    tau = sigmas * (t_ends - t_starts)
    counts = torch.bincount(ray_indices, minlength=num_rays) if ray_counts is None else ray_counts
    if ray_offsets is None:
        ray_offsets = torch.cumsum(counts, 0) - counts
    if tau.numel() == 0:
        return tau, torch.ones_like(tau), tau.new_ones(num_rays)
    tau64 = tau.double()
    exclusive_global = torch.cumsum(tau64, 0) - tau64
    first = ray_offsets.clamp(max=tau.numel() - 1)
    ray_base = torch.index_select(exclusive_global, 0, first)  # (R,)
    exclusive = exclusive_global - torch.index_select(ray_base, 0, ray_indices)
    last = (ray_offsets + counts - 1).clamp(min=0, max=tau.numel() - 1)
    total = torch.index_select(exclusive_global, 0, last) + torch.index_select(tau64, 0, last) - ray_base
    total = torch.where(counts > 0, total, torch.zeros_like(total))
    # T below e^-60 (and any weight below 1e-30) is stored as exactly 0: denormal floats are
    # ~100x slower on x86 CPUs, and such values change no result.
    trans = torch.where(exclusive > 60.0, 0.0, torch.exp(-exclusive)).to(tau.dtype)
    weights = trans * -torch.expm1(-tau)
    weights = torch.where(weights > 1e-30, weights, 0.0)
    escaped = torch.exp(-total).to(tau.dtype)
    return weights, trans, escaped


def lookup_table(values: Tensor, lookup: str) -> Tensor:
    """Per-voxel values (B, C, X, Y, Z) as the rows a sampler's ``index`` points into.

    Returns:
        ``"voxel"``: (B*X*Y*Z, 1, C); ``"dual"``: (B*(X+1)*(Y+1)*(Z+1), 8, C), the 8 voxel
        centres around each cell of the zero-padded grid (see :mod:`radocc.ops.samplers`).
        Differentiable (slices and copies only).
    """
    b, c, x, y, z = values.shape
    if lookup == "voxel":
        return values.movedim(1, -1).reshape(-1, 1, c).contiguous()
    if lookup == "dual":
        p = F.pad(values, (1, 1, 1, 1, 1, 1))
        corners = [
            p[:, :, dx : dx + x + 1, dy : dy + y + 1, dz : dz + z + 1]
            for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)
        ]
        return torch.stack(corners, dim=-1).permute(0, 2, 3, 4, 5, 1).reshape(-1, 8, c)
    raise ValueError(f"unknown lookup {lookup!r}")


class _AccumulateRows(torch.autograd.Function):
    """out[r] = sum over samples s of ray r, sum over k: coef[s, k] * table[index[s], k, :].

    Forward and backward run in chunks of samples, with one ``index_select`` (and, backward, one
    ``index_add_``) of whole (K * C) rows per sample, so no (samples x K x C) tensor is ever held
    whole and the looked-up rows are recomputed in backward instead of stored.
    """

    CHUNK = 1 << 13

    @staticmethod
    def forward(ctx, coef, table, index, sample_rays, num_rays):
        # coef (S, K), table (N, K, C), index (S,), sample_rays (S,)
        ctx.save_for_backward(coef, table, index, sample_rays)
        n, k, c = table.shape
        rows_table = table.reshape(n, k * c)
        out = table.new_zeros(num_rays, c)
        step = _AccumulateRows.CHUNK
        for s0 in range(0, index.numel(), step):
            sl = slice(s0, s0 + step)
            idx = index[sl]
            flat = (idx[:, None] * k + torch.arange(k, device=idx.device)).reshape(-1)
            offsets = torch.arange(0, flat.numel(), k, device=idx.device)
            per_sample = F.embedding_bag(
                flat, table.view(n * k, c), offsets, mode="sum", per_sample_weights=coef[sl].reshape(-1)
            )
            out.index_add_(0, sample_rays[sl], per_sample)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        coef, table, index, sample_rays = ctx.saved_tensors
        need_coef, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        n, k, c = table.shape
        grad_coef = torch.empty_like(coef) if need_coef else None
        grad_table = table.new_zeros(n, k * c) if need_table else None
        rows_table = table.reshape(n, k * c)
        grad_out = grad_out.contiguous()
        for s0 in range(0, index.numel(), _AccumulateRows.CHUNK):
            sl = slice(s0, s0 + _AccumulateRows.CHUNK)
            idx = index[sl]
            g = torch.index_select(grad_out, 0, sample_rays[sl])  # (s, C)
            if need_coef:
                rows = torch.index_select(rows_table, 0, idx).view(-1, k, c)
                grad_coef[sl] = torch.bmm(rows, g.unsqueeze(-1)).squeeze(-1)
            if need_table:
                grad_table.index_add_(0, idx, (coef[sl].unsqueeze(-1) * g.unsqueeze(1)).reshape(-1, k * c))
        return grad_coef, (None if grad_table is None else grad_table.view(n, k, c)), None, None, None


def accumulate_along_rays(weights: Tensor, values: Tensor, samples: RaySamples) -> Tensor:
    """Rendered features: sum over a ray's samples of w_i times the values looked up there.

    Args:
        weights: (S,) per-sample weights.
        values: (B, C, X, Y, Z) per-voxel values (semantic logits, probabilities, features).
        samples: the samples the weights belong to.
    Returns:
        (R, C), differentiable with respect to weights and values.
    """
    table = lookup_table(values, samples.lookup)
    coef = weights[:, None] * samples.coef.to(weights.dtype)
    index, rays = samples.index, samples.ray_indices
    if samples.lookup == "dual" or not samples.exact:
        # Consecutive samples of a ray in the same cell share a row: sum their coefficients
        # first (exact, the sum is linear), which halves the lookups at 0.2 m steps.
        new = torch.ones_like(index, dtype=torch.bool)
        new[1:] = (index[1:] != index[:-1]) | (rays[1:] != rays[:-1])
        group = torch.cumsum(new, 0) - 1
        first = torch.nonzero(new).squeeze(1)
        coef = coef.new_zeros(first.numel(), coef.shape[1]).index_add(0, group, coef)
        index, rays = index[first], rays[first]
    return _AccumulateRows.apply(coef, table, index, rays, samples.num_rays)


def sample_density(density: Tensor, samples: RaySamples) -> Tensor:
    """Density at each sample: (B, X, Y, Z) -> (S,)."""
    coef = samples.coef.to(density.dtype)
    if samples.lookup == "voxel":  # K = 1: the flat volume is the table
        return torch.index_select(density.reshape(-1), 0, samples.index) * coef[:, 0]
    table = lookup_table(density[:, None], samples.lookup)[..., 0]  # (N, K)
    return (torch.index_select(table, 0, samples.index) * coef).sum(dim=-1)


def _interval_expectation(tau: Tensor) -> Tensor:
    """h(x) = (1 - e^-x)/x - e^-x, with h ~ x/2 near 0 (finite value and gradient everywhere)."""
    small = tau < 1e-4
    x = torch.where(small, torch.ones_like(tau), tau)
    h = -torch.expm1(-x) / x - torch.exp(-x)
    return torch.where(small, tau * (0.5 - tau / 3.0), h)


def render_samples(
    density: Tensor,
    semantics: Tensor | None,
    samples: RaySamples,
    early_stop_eps: float = 0.0,
) -> RenderOutput:
    """Render volumes at precomputed samples (so several volumes can share one set of samples).

    Args:
        density: (B, X, Y, Z) density per metre.
        semantics: (B, C, X, Y, Z) semantic logits (or any per-voxel features), or None.
        samples: from :func:`sample_uniform` or :func:`traverse_voxels` on the same grid.
        early_stop_eps: early ray termination for the semantics: samples whose transmittance
            T_i is below it are left out of the semantic sum (each ray's kept samples are a
            prefix, since T falls along the ray). The change to a rendered logit is at most
            ``T_cut * max|s|``. Depth, weights and escaped mass always use every sample.
    """
    sigmas = sample_density(density, samples)
    r = samples.num_rays
    t_starts = samples.t_starts.to(density.dtype)
    t_ends = samples.t_ends.to(density.dtype)
    weights, trans, escaped = render_weight_from_density(
        t_starts, t_ends, sigmas, samples.ray_indices, r, samples.ray_offsets, samples.ray_counts
    )
    if samples.exact:
        delta = t_ends - t_starts
        contrib = weights * t_starts + trans * delta * _interval_expectation(sigmas * delta)
    else:
        contrib = weights * samples.t_points.to(density.dtype)
    depth = torch.zeros(r, device=density.device, dtype=density.dtype).index_add(
        0, samples.ray_indices, contrib
    )
    sem = None
    if semantics is not None:
        if early_stop_eps > 0:
            keep = trans.detach() >= early_stop_eps
            sem = accumulate_along_rays(weights[keep], semantics, samples.select(keep))
        else:
            sem = accumulate_along_rays(weights, semantics, samples)
    return RenderOutput(depth, sem, weights, trans, escaped, samples)


def make_samples(
    rays: Rays,
    grid: VoxelGrid,
    sampler: str = "voxel",
    step_size: float = 0.2,
    near: float = 0.0,
    far: float = math.inf,
    interpolation: str = "trilinear",
    depth_scale: Tensor | None = None,
    fixed_stepsize: float = 0.5,
) -> RaySamples:
    """The samples of any sampler behind one call (see :mod:`radocc.ops.samplers`).

    ``"fixed"`` (the authors' code) ignores ``step_size``, ``near`` and ``far``: its spacing and count
    come from the grid and ``fixed_stepsize`` (voxel units; the authors pass their depth-bin step, 0.5;
    :func:`~radocc.ops.samplers.authors_step`, :func:`~radocc.ops.samplers.authors_num_samples`), and
    ``depth_scale`` (R,) turns them into z-depth steps (see :func:`~radocc.ops.samplers.sample_fixed`)."""
    if sampler == "voxel":
        return traverse_voxels(rays, grid, near=near, far=far)
    if sampler == "uniform":
        return sample_uniform(rays, grid, step_size, near=near, far=far, interpolation=interpolation)
    if sampler == "fixed":
        return sample_fixed(rays, grid, authors_step(grid, fixed_stepsize), authors_num_samples(grid, fixed_stepsize),
                            depth_scale)
    raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")


def render_volume(
    density: Tensor,
    semantics: Tensor | None,
    rays: Rays,
    grid: VoxelGrid,
    sampler: str = "voxel",
    step_size: float = 0.2,
    near: float = 0.0,
    far: float = math.inf,
    interpolation: str = "trilinear",
    early_stop_eps: float = 0.0,
) -> RenderOutput:
    """Render depth and semantics of R rays through batched occupancy volumes.

    Args:
        density: (B, X, Y, Z) float, density per metre on ``grid`` (ego frame, Occ3D order).
        semantics: (B, C, X, Y, Z) float semantic logits, or None.
        rays: R rays in the same (BEV-augmented) ego frame; ``rays.batch`` picks the volume.
        grid: voxel grid; ``grid.shape`` must equal density's (X, Y, Z).
        sampler: ``"voxel"`` (exact traversal, the default) or ``"uniform"`` (Alg. 1).
        step_size: metres between uniform samples. near, far: distance limits.
        interpolation: uniform sampler's lookup, ``"trilinear"`` (Alg. 1) or ``"nearest"``.
        early_stop_eps: early ray termination for the semantic sum (see :func:`render_samples`);
            0 renders every sample.
    Returns:
        :class:`RenderOutput`. Differentiable with respect to density and semantics.
    """
    if density.dim() != 4 or tuple(density.shape[1:]) != grid.shape:
        raise ValueError(f"density must be (B, {', '.join(map(str, grid.shape))}), got {tuple(density.shape)}")
    if semantics is not None and (
        semantics.dim() != 5
        or semantics.shape[0] != density.shape[0]
        or tuple(semantics.shape[2:]) != grid.shape
    ):
        raise ValueError(
            f"semantics must be (B, C, {', '.join(map(str, grid.shape))}) with B = {density.shape[0]}, "
            f"got {tuple(semantics.shape)}"
        )
    if len(rays) and int(rays.batch.max()) >= density.shape[0]:
        raise ValueError(f"rays.batch refers to volume {int(rays.batch.max())}, but B = {density.shape[0]}")
    samples = make_samples(rays, grid, sampler, step_size, near, far, interpolation)
    return render_samples(density, semantics, samples, early_stop_eps)


class VolumeRenderer(nn.Module):
    """Thin module around :func:`render_volume` that holds the grid and sampler settings."""

    def __init__(
        self,
        grid: VoxelGrid,
        sampler: str = "voxel",
        step_size: float = 0.2,
        near: float = 0.0,
        far: float = math.inf,
        interpolation: str = "trilinear",
        early_stop_eps: float = 0.0,
    ) -> None:
        super().__init__()
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        self.grid, self.sampler, self.step_size = grid, sampler, step_size
        self.near, self.far, self.interpolation = near, far, interpolation
        self.early_stop_eps = early_stop_eps

    def forward(self, density: Tensor, semantics: Tensor | None, rays: Rays) -> RenderOutput:
        return render_volume(
            density, semantics, rays, self.grid, self.sampler, self.step_size, self.near, self.far,
            self.interpolation, self.early_stop_eps,
        )
