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
    ray_starts,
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
    offsets = ray_starts(counts)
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
        ray_offsets = ray_starts(counts)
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
        return _DualTable.apply(values).reshape(-1, 8, c)
    raise ValueError(f"unknown lookup {lookup!r}")


_CORNERS = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]


class _DualTable(torch.autograd.Function):
    """(B, C, X, Y, Z) -> (B, X+1, Y+1, Z+1, 8, C): for each cell of the zero-padded grid's dual, its 8
    corner voxels. Written straight into the final layout (one copy per corner; stacking and permuting
    copied the 8 x C x cells table twice), and its backward adds the 8 corner slices into one padded
    gradient (plain autograd made a zero-filled padded volume per corner)."""

    @staticmethod
    def forward(ctx, values):
        b, c, x, y, z = values.shape
        p = F.pad(values, (1, 1, 1, 1, 1, 1)).movedim(1, -1)  # (B, X+2, Y+2, Z+2, C)
        out = values.new_empty(b, x + 1, y + 1, z + 1, 8, c)
        for k, (dx, dy, dz) in enumerate(_CORNERS):
            out[:, :, :, :, k] = p[:, dx : dx + x + 1, dy : dy + y + 1, dz : dz + z + 1]
        ctx.shape = values.shape
        return out

    @staticmethod
    def backward(ctx, grad):
        b, c, x, y, z = ctx.shape
        g = grad.new_zeros(b, x + 2, y + 2, z + 2, c)
        for k, (dx, dy, dz) in enumerate(_CORNERS):
            g[:, dx : dx + x + 1, dy : dy + y + 1, dz : dz + z + 1] += grad[:, :, :, :, k]
        return g[:, 1 : x + 1, 1 : y + 1, 1 : z + 1].movedim(-1, 1)


def _add_rows(out: Tensor, index: Tensor, rows: Tensor) -> None:
    """``out.index_add_(0, index, rows)`` as a scatter_add_ with a stride-0 expanded index: the same sums
    in the same order, 1.6x faster on this CPU for (32,768, 17) rows (index_add_ copies the index first)."""
    out.scatter_add_(0, index[:, None].expand(-1, rows.shape[1]), rows)


class _AccumulateRows(torch.autograd.Function):
    """out[r] = sum over samples s of ray r, sum over k: coef[s, k] * table[index[s], k, :].

    Forward and backward run in chunks of samples, with one ``index_select`` (and, backward, one
    ``index_add_``) of whole (K * C) rows per sample, so no (samples x K x C) tensor is ever held
    whole and the looked-up rows are recomputed in backward instead of stored.
    """

    CHUNK = 1 << 15

    @staticmethod
    def chunk(k: int) -> int:
        """Samples per chunk: 32,768 for voxel lookups (K = 1; at 80,000 rays of the renderer benchmark
        8,192 took 4.07 s, 32,768 3.46 s, 131,072 3.76 s: fewer Python steps, still in cache), 8,192
        (65,536 rows) for trilinear ones (K = 8)."""
        return _AccumulateRows.CHUNK if k == 1 else _AccumulateRows.CHUNK >> 2

    @staticmethod
    def forward(ctx, coef, table, index, sample_rays, num_rays):
        # coef (S, K), table (N, K, C), index (S,), sample_rays (S,)
        ctx.save_for_backward(coef, table, index, sample_rays)
        n, k, c = table.shape
        out = table.new_zeros(num_rays, c)
        step = _AccumulateRows.chunk(k)
        for s0 in range(0, index.numel(), step):
            sl = slice(s0, s0 + step)
            idx, rays = index[sl], sample_rays[sl]
            flat = (idx[:, None] * k + torch.arange(k, device=idx.device)).reshape(-1) if k > 1 else idx
            # one bag per ray (samples are stored ray after ray), so embedding_bag sums each ray's rows
            # itself; only the chunk's few per-ray sums are then added into out
            new = torch.ones_like(rays, dtype=torch.bool)
            new[1:] = rays[1:] != rays[:-1]
            starts = torch.nonzero(new).squeeze(1)
            per_ray = F.embedding_bag(flat, table.view(n * k, c), starts * k, mode="sum",
                                      per_sample_weights=coef[sl].reshape(-1))
            _add_rows(out, rays[starts], per_ray)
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
        step = _AccumulateRows.chunk(k)
        for s0 in range(0, index.numel(), step):
            sl = slice(s0, s0 + step)
            idx = index[sl]
            g = torch.index_select(grad_out, 0, sample_rays[sl])  # (s, C)
            if need_coef:
                rows = torch.index_select(rows_table, 0, idx).view(-1, k, c)
                grad_coef[sl] = torch.bmm(rows, g.unsqueeze(-1)).squeeze(-1)
            if need_table:
                _add_rows(grad_table, idx, (coef[sl].unsqueeze(-1) * g.unsqueeze(1)).reshape(-1, k * c))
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


def _expectation_terms(tau: Tensor, e: Tensor, alpha: Tensor, grad: bool) -> tuple[Tensor, Tensor | None]:
    """h(tau) of :func:`_interval_expectation` and (``grad``) h'(tau) = e^-tau - h / tau, from
    e = e^-tau and alpha = 1 - e^-tau, with few temporaries; near 0, h ~ x/2 - x^2/3, h' ~ 1/2 - 2x/3."""
    small = tau < 1e-4
    x = tau.masked_fill(small, 1.0)
    h = torch.div(alpha, x).sub_(e)
    h = torch.where(small, tau * (0.5 - tau / 3.0), h)
    if not grad:
        return h, None
    hp = torch.div(h, x).neg_().add_(e)
    return h, torch.where(small, 0.5 - tau * (2.0 / 3.0), hp)


class _Composite(torch.autograd.Function):
    """Weights, transmittance, escaped mass and depth of packed samples in one pass, with an analytic
    backward that recomputes the exclusive sums instead of keeping the ~15 intermediate (S,) tensors
    plain autograd holds (the reference is :func:`render_weight_from_density` plus the depth sum in
    :func:`render_samples`, which the tests compare it with, values and gradients).

    For a ray with optical depths tau_i, T_i = exp(-sum_{j<i} tau_j), a_i = 1 - e^-tau_i, w_i = T_i a_i,
    depth = sum_i T_i b_i with b_i = a_i t0_i + delta_i h(tau_i) (exact intervals) or a_i t_i (points).
    With the upstream gradients, L = sum_i T_i (g_w a_i + g_T + g_D b_i) + g_esc T_{N+1}, so
    dL/dtau_k = T_k (g_w a'_k + g_D b'_k) - sum_{i>k} T_i (g_w a_i + g_T + g_D b_i) - g_esc T_{N+1}:
    one reversed per-ray sum, taken as a float64 cumulative sum minus its value at the ray's end.
    The cut-offs of the reference (T = 0 below e^-60, w = 0 below 1e-30) are kept, gradients included.
    """

    @staticmethod
    def forward(ctx, sigmas, delta, t_depth, ray_indices, ray_offsets, ray_counts, num_rays, exact):
        n = sigmas.numel()
        tau = sigmas * delta
        inclusive = torch.cumsum(tau, 0, dtype=torch.float64)
        first = ray_offsets.clamp(max=n - 1)
        last = (ray_offsets + ray_counts - 1).clamp(min=0, max=n - 1)
        ray_base = torch.index_select(inclusive, 0, first) - torch.index_select(tau, 0, first)  # (R,) float64
        total = torch.where(ray_counts > 0, torch.index_select(inclusive, 0, last) - ray_base, torch.zeros_like(ray_base))
        exclusive = inclusive.sub_(tau).sub_(torch.index_select(ray_base, 0, ray_indices))  # in place, float64
        cut = exclusive > 60.0
        trans = exclusive.neg_().exp_().to(tau.dtype).masked_fill_(cut, 0.0)
        del exclusive, cut
        alpha = -torch.expm1(-tau)
        weights = trans * alpha
        weights.masked_fill_(~(weights > 1e-30), 0.0)
        escaped = torch.exp(-total).to(tau.dtype)
        if exact:
            h, _ = _expectation_terms(tau, torch.exp(-tau), alpha, grad=False)
            b = alpha.mul_(t_depth).add_(h.mul_(delta))
            del h
        else:
            b = alpha.mul_(t_depth)
        depth = tau.new_zeros(num_rays).index_add_(0, ray_indices, b.mul_(trans))
        ctx.save_for_backward(tau, delta, t_depth, trans, weights, escaped, ray_indices, ray_offsets, ray_counts)
        ctx.exact = exact
        return weights, trans, escaped, depth

    @staticmethod
    def backward(ctx, g_w, g_t, g_esc, g_d):
        tau, delta, t_depth, trans, weights, escaped, ray_indices, ray_offsets, ray_counts = ctx.saved_tensors
        n = tau.numel()
        e = torch.exp(-tau)
        alpha = -torch.expm1(-tau)
        q = torch.zeros_like(tau)  # each sample's value times its upstream gradient, before the factor T_i
        g_tau = torch.zeros_like(tau)  # the local part: dL/dtau_k through sample k itself, before T_k
        if g_w is not None:
            g_w = g_w.masked_fill(~(weights > 0), 0.0)
            q.addcmul_(g_w, alpha)
            g_tau.addcmul_(g_w, e)
        if g_t is not None:
            q.add_(g_t)
        if g_d is not None:
            g_d_s = torch.index_select(g_d, 0, ray_indices)
            if ctx.exact:
                h, hp = _expectation_terms(tau, e, alpha, grad=True)
                q.addcmul_(g_d_s, alpha.mul_(t_depth).add_(h.mul_(delta)))
                g_tau.addcmul_(g_d_s, hp.mul_(delta).addcmul_(e, t_depth))
                del h, hp
            else:
                q.addcmul_(g_d_s, alpha.mul_(t_depth))
                g_tau.addcmul_(g_d_s, e.mul(t_depth))
        q.mul_(trans)
        g_tau.mul_(trans)
        inclusive = torch.cumsum(q, 0, dtype=torch.float64)
        del q
        last = (ray_offsets + ray_counts - 1).clamp(min=0, max=n - 1)
        end = torch.index_select(torch.index_select(inclusive, 0, last), 0, ray_indices)
        g_tau.sub_(end.sub_(inclusive).to(tau.dtype))  # minus sum_{i>k} of the ray's values
        del inclusive, end
        if g_esc is not None:
            g_tau.sub_(torch.index_select(g_esc * escaped, 0, ray_indices))
        return g_tau.mul_(delta), None, None, None, None, None, None, None


def composite(sigmas: Tensor, samples: RaySamples, t_starts: Tensor, t_ends: Tensor
              ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """(weights, transmittance, escaped, depth) of packed samples: :func:`render_weight_from_density`
    and the depth sum of :func:`render_samples` fused (same values; an analytic backward)."""
    delta = t_ends - t_starts
    t_depth = t_starts if samples.exact else samples.t_points.to(sigmas.dtype)
    if sigmas.numel() == 0:
        r = samples.num_rays
        return sigmas, torch.ones_like(sigmas), sigmas.new_ones(r), sigmas.new_zeros(r)
    return _Composite.apply(sigmas, delta, t_depth, samples.ray_indices, samples.ray_offsets, samples.ray_counts,
                            samples.num_rays, samples.exact)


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
    t_starts = samples.t_starts.to(density.dtype)
    t_ends = samples.t_ends.to(density.dtype)
    weights, trans, escaped, depth = composite(sigmas, samples, t_starts, t_ends)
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
    keep_outside: bool = True,
) -> RaySamples:
    """The samples of any sampler behind one call (see :mod:`radocc.ops.samplers`).

    ``"fixed"`` (the authors' code) ignores ``step_size``, ``near`` and ``far``: its spacing and count
    come from the grid and ``fixed_stepsize`` (voxel units; the authors pass their depth-bin step, 0.5;
    :func:`~radocc.ops.samplers.authors_step`, :func:`~radocc.ops.samplers.authors_num_samples`), and
    ``depth_scale`` (R,) turns them into z-depth steps, and ``keep_outside=False`` leaves out its samples
    outside the box (see :func:`~radocc.ops.samplers.sample_fixed`)."""
    if sampler == "voxel":
        return traverse_voxels(rays, grid, near=near, far=far)
    if sampler == "uniform":
        return sample_uniform(rays, grid, step_size, near=near, far=far, interpolation=interpolation)
    if sampler == "fixed":
        return sample_fixed(rays, grid, authors_step(grid, fixed_stepsize), authors_num_samples(grid, fixed_stepsize),
                            depth_scale, keep_outside)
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
