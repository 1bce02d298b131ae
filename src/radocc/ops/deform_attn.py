"""Multi-scale deformable attention (Deformable DETR; the sampling core of TPVFormer), in pure PyTorch.

Each query attends to a few sampled locations per head and feature level: the features are read by
bilinear interpolation at those locations and summed with per-location weights. This is the
computation of mmcv's ``multi_scale_deformable_attn_pytorch`` (the reference its CUDA kernel is
tested against): locations are normalised to [0, 1] per level, x to the right and y down, a pixel's
centre at ((i + 0.5) / W, (j + 0.5) / H), and locations outside a map read zeros.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["multi_scale_deformable_attention", "MultiScaleDeformableAttention"]


def multi_scale_deformable_attention(value: Tensor, spatial_shapes: list[tuple[int, int]], sampling_locations: Tensor,
                                     attention_weights: Tensor) -> Tensor:
    """Weighted sum of bilinear samples of multi-level feature maps.

    Args:
        value: (B, S, M, D) the flattened maps of every level (row-major, level after level:
            S = sum of H_l * W_l), M heads of D channels.
        spatial_shapes: L pairs (H_l, W_l).
        sampling_locations: (B, Q, M, L, P, 2) normalised (x, y) in [0, 1] per level; outside reads 0.
        attention_weights: (B, Q, M, L, P), used as given (softmax them beforehand if wanted).
    Returns:
        (B, Q, M * D).
    """
    b, s, m, d = value.shape
    _, q, m2, L, p, two = sampling_locations.shape
    if m2 != m or two != 2 or L != len(spatial_shapes):
        raise ValueError(f"sampling_locations {tuple(sampling_locations.shape)} do not match value {tuple(value.shape)} "
                         f"and {len(spatial_shapes)} levels")
    if attention_weights.shape != (b, q, m, L, p):
        raise ValueError(f"attention_weights must be {(b, q, m, L, p)}, got {tuple(attention_weights.shape)}")
    sizes = [h * w for h, w in spatial_shapes]
    if sum(sizes) != s:
        raise ValueError(f"value has {s} positions, the spatial shapes sum to {sum(sizes)}")
    levels = value.split(sizes, dim=1)
    grids = 2 * sampling_locations - 1  # grid_sample's [-1, 1], align_corners=False
    out = value.new_zeros(b * m, d, q, p)
    for lvl, (h, w) in enumerate(spatial_shapes):
        v = levels[lvl].permute(0, 2, 3, 1).reshape(b * m, d, h, w)  # (B*M, D, H, W)
        g = grids[:, :, :, lvl].transpose(1, 2).reshape(b * m, q, p, 2)
        sampled = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)  # (B*M, D, Q, P)
        a = attention_weights[:, :, :, lvl].transpose(1, 2).reshape(b * m, 1, q, p)
        out = out + sampled * a
    return out.sum(-1).view(b, m, d, q).permute(0, 3, 1, 2).reshape(b, q, m * d)


class MultiScaleDeformableAttention(torch.nn.Module):
    """Deformable attention as a layer: from each query, sampling offsets (around its reference
    points) and softmax weights over the L levels x P points of each head; values projected, output
    projected. Offsets are in units of each level's pixels, so ``offset / (W_l, H_l)`` is added to the
    normalised reference points.

    ``forward(query (B, Q, C), value (B, S, C), spatial_shapes, reference_points, key_mask (B, Q) or None)
    -> (B, Q, C)``: ``reference_points`` (B, Q, R, 2) in [0, 1], the same on every level, or
    (B, Q, L, R, 2), one set per level; each reference point gets ``points // R`` offsets;
    ``key_mask`` zeroes the output of queries with no valid reference (it is not a softmax mask).
    """

    def __init__(self, channels: int, heads: int, levels: int, points: int) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels {channels} must be divisible by heads {heads}")
        self.channels, self.heads, self.levels, self.points = channels, heads, levels, points
        self.sampling_offsets = torch.nn.Linear(channels, heads * levels * points * 2)
        self.attention_weights = torch.nn.Linear(channels, heads * levels * points)
        self.value_proj = torch.nn.Linear(channels, channels)
        self.output_proj = torch.nn.Linear(channels, channels)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable DETR's start: zero offset weights, the heads' offsets fanned out on a circle
        (the p-th point p + 1 pixels out), uniform attention."""
        import math

        torch.nn.init.zeros_(self.sampling_offsets.weight)
        theta = torch.arange(self.heads, dtype=torch.float32) * (2 * math.pi / self.heads)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = grid / grid.abs().amax(-1, keepdim=True)
        grid = grid.view(self.heads, 1, 1, 2).repeat(1, self.levels, self.points, 1)
        grid = grid * torch.arange(1, self.points + 1, dtype=torch.float32).view(1, 1, -1, 1)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.reshape(-1))
        torch.nn.init.zeros_(self.attention_weights.weight)
        torch.nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            torch.nn.init.xavier_uniform_(lin.weight)
            torch.nn.init.zeros_(lin.bias)

    def forward(self, query: Tensor, value: Tensor, spatial_shapes: list[tuple[int, int]], reference_points: Tensor,
                key_mask: Tensor | None = None) -> Tensor:
        b, q, c = query.shape
        m, L, p = self.heads, self.levels, self.points
        if reference_points.dim() == 4:
            reference_points = reference_points[:, :, None].expand(b, q, L, *reference_points.shape[2:])
        r = reference_points.shape[3]
        if self.points % r:
            raise ValueError(f"points {self.points} must be a multiple of the {r} reference points per query")
        v = self.value_proj(value).view(b, value.shape[1], m, c // m)
        off = self.sampling_offsets(query).view(b, q, m, L, p, 2)
        wh = torch.tensor([[w, h] for h, w in spatial_shapes], dtype=query.dtype, device=query.device)  # (L, 2)
        ref = reference_points[:, :, None, :, :, None, :].expand(b, q, 1, L, r, p // r, 2).reshape(b, q, 1, L, p, 2)
        loc = ref + off / wh[None, None, None, :, None, :]
        attn = self.attention_weights(query).view(b, q, m, L * p).softmax(-1).view(b, q, m, L, p)
        out = self.output_proj(multi_scale_deformable_attention(v, spatial_shapes, loc, attn))
        if key_mask is not None:
            out = out * key_mask[..., None].to(out.dtype)
        return out
