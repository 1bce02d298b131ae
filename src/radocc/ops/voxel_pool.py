"""LSS view transform pieces: frustum points, voxel-pool indices, scatter-add pooling, volume warping.

Pure tensor functions (BEVDet's "voxel pooling" by index/scatter-add with indices computed once per
batch geometry and reused for every channel). :func:`voxel_pool_outer` pools the LSS outer product of depth
and context without forming it (BEVPoolv2's idea, in PyTorch ops with a hand-written backward); its
reference is :func:`voxel_pool` of the formed product, which it is tested against.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from radocc.ops.grid import VoxelGrid, float32_geometry

__all__ = ["frustum_points", "voxel_pool_index", "voxel_pool", "voxel_pool_outer", "warp_volume"]


@float32_geometry
def frustum_points(
    K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor, feat_hw: tuple[int, int], image_hw: tuple[int, int],
    depths: Tensor,
) -> Tensor:
    """Ego points of every (depth bin, feature pixel) of every view.

    Args:
        K: (B, N, 3, 3); cam2ego: (B, N, 4, 4); img_aug: (B, N, 3, 3); bda: (B, 4, 4).
        feat_hw: feature map size (h, w); image_hw: augmented image size (H, W).
        depths: (D,) z-depths (camera frame) of the bins, metres.
    Returns:
        (B, N, D, h, w, 3) points in the BEV-augmented ego frame.
    """
    h, w = feat_hw
    H, W = image_hw
    dev, dt = K.device, K.dtype
    v, u = torch.meshgrid((torch.arange(h, device=dev, dtype=dt) + 0.5) * (H / h),
                          (torch.arange(w, device=dev, dtype=dt) + 0.5) * (W / w), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], -1)  # (h, w, 3) augmented-image pixel centres
    M = torch.linalg.inv(img_aug @ K)  # (B, N, 3, 3): augmented pixel -> camera ray with z = 1
    rays = torch.einsum("bnij,hwj->bnhwi", M, pix)
    pts_cam = rays[:, :, None] * depths.to(dt)[None, None, :, None, None, None]  # (B, N, D, h, w, 3)
    R = bda[:, None, :3, :3] @ cam2ego[..., :3, :3]  # (B, N, 3, 3)
    t = (bda[:, None, :3, :3] @ cam2ego[..., :3, 3:4])[..., 0] + bda[:, None, :3, 3]
    return torch.einsum("bnij,bndhwj->bndhwi", R, pts_cam) + t[:, :, None, None, None, :]


def voxel_pool_index(points: Tensor, grid: VoxelGrid) -> tuple[Tensor, Tensor]:
    """(B, ..., 3) points -> flat index into (B * X * Y * Z) voxels (B, ...) and an inside mask."""
    b = points.shape[0]
    idx, inside = grid.voxel_index(points)
    flat = grid.flat_index(idx) + torch.arange(b, device=points.device).view(b, *([1] * (points.dim() - 2))) * grid.num_voxels
    return flat, inside


def _as_volume(vol: Tensor, batch_size: int, grid: VoxelGrid) -> Tensor:
    """Pooled voxel rows (B * X * Y * Z, C) as the volume (B, C, X, Y, Z)."""
    return vol.view(batch_size, *grid.shape, vol.shape[-1]).permute(0, 4, 1, 2, 3).contiguous()


def voxel_pool(features: Tensor, index: Tensor, inside: Tensor, batch_size: int, grid: VoxelGrid) -> Tensor:
    """Sum features of points into their voxels.

    Args:
        features: (B, ..., C) per point; index, inside: (B, ...) from :func:`voxel_pool_index`.
    Returns:
        (B, C, X, Y, Z).
    """
    c = features.shape[-1]
    n = batch_size * grid.num_voxels
    # points outside the grid go to one extra dump row that is dropped (no boolean indexing, so the
    # op keeps static shapes and exports to ONNX)
    flat_i = torch.where(inside.reshape(-1), index.reshape(-1), torch.full_like(index.reshape(-1), n))
    # sums in at least float32: a bfloat16 feature (autocast) would lose its low bits to every point added
    acc = torch.promote_types(features.dtype, torch.float32)
    vol = features.new_zeros(n + 1, c, dtype=acc).index_add(0, flat_i, features.reshape(-1, c).to(acc))
    return _as_volume(vol[:n], batch_size, grid)


def _bag_offsets(ids: Tensor, n: int) -> Tensor:
    """Start of each of ``n`` bags in ``ids`` sorted ascending (empty bags included)."""
    off = torch.zeros(n, dtype=torch.long, device=ids.device)
    off[1:] = torch.bincount(ids, minlength=n).cumsum(0)[:-1]
    return off


class _OuterPool(torch.autograd.Function):
    """out[r] = sum of vals[i] * ctx[cols[i]] over the points i with rows[i] = r, for points sorted by ``cols``.

    Both passes are weighted bag sums (``F.embedding_bag``: gather, scale and add in one kernel, no (points, C)
    tensor): the forward over the points sorted by voxel, the context's gradient over the points as given (by
    pixel); the weights' gradient is a row-wise dot of the voxels' gradients and the pixels' context."""

    @staticmethod
    def forward(fctx, vals: Tensor, rows: Tensor, cols: Tensor, ctx: Tensor, n: int) -> Tensor:
        fctx.save_for_backward(vals, rows, cols, ctx)
        order = torch.argsort(rows)
        return F.embedding_bag(cols[order], ctx, _bag_offsets(rows, n), mode="sum", per_sample_weights=vals[order])

    @staticmethod
    def backward(fctx, grad: Tensor):
        vals, rows, cols, ctx = fctx.saved_tensors
        grad = grad.contiguous()
        g_ctx = g_vals = None
        if fctx.needs_input_grad[3]:
            g_ctx = F.embedding_bag(rows, grad, _bag_offsets(cols, ctx.shape[0]), mode="sum", per_sample_weights=vals)
        if fctx.needs_input_grad[0]:
            p, c = len(rows), ctx.shape[1]
            g_vals = torch.bmm(grad.index_select(0, rows).view(p, 1, c), ctx.index_select(0, cols).view(p, c, 1)).view(p)
        return g_vals, None, None, g_ctx, None


def voxel_pool_outer(depth: Tensor, context: Tensor, index: Tensor, inside: Tensor, batch_size: int,
                     grid: VoxelGrid) -> Tensor:
    """The LSS pooling of ``depth`` x ``context`` without forming their outer product.

    Equal to ``voxel_pool((depth[:, :, :, None] * context[:, :, None]).permute(0, 1, 2, 4, 5, 3), ...)`` (the
    lifted (B, N, D, h, w, C) frustum features summed into their voxels) up to the order of the sums: every
    frustum point inside the grid adds its depth probability times its pixel's context vector to its
    voxel. Points outside the grid are dropped first (a data-dependent count, so this is the training path;
    the ONNX export pools its own way), and neither pass materialises the (B, N, D, h, w, C) product, which
    at the study_hr preset is 27 M values, two thirds of them outside the grid.

    Args:
        depth: (B, N, D, h, w) per-bin weights (the lift's depth probabilities).
        context: (B, N, C, h, w) per-pixel features.
        index, inside: (B, N, D, h, w) from :func:`voxel_pool_index` on the frustum points.
    Returns:
        (B, C, X, Y, Z), in at least float32 (as :func:`voxel_pool`).
    """
    b, n, d, h, w = depth.shape
    c = context.shape[2]
    if tuple(context.shape) != (b, n, c, h, w) or tuple(index.shape) != (b, n, d, h, w) or index.shape != inside.shape:
        raise ValueError(f"voxel_pool_outer: depth {tuple(depth.shape)}, context {tuple(context.shape)}, index "
                         f"{tuple(index.shape)} and inside {tuple(inside.shape)} do not match")
    acc = torch.promote_types(torch.promote_types(depth.dtype, context.dtype), torch.float32)
    by_pixel = (0, 1, 3, 4, 2)  # points in (b, n, y, x, d) order: a pixel's bins together, pixels ascending
    sel = inside.permute(by_pixel).reshape(-1).nonzero().squeeze(1)
    cols = sel // d  # each point's pixel, the row of ``ctx``
    ctx = context.to(acc).permute(by_pixel).reshape(b * n * h * w, c)
    vals = depth.to(acc).permute(by_pixel).reshape(-1)[sel]
    vol = _OuterPool.apply(vals, index.permute(by_pixel).reshape(-1)[sel], cols, ctx, batch_size * grid.num_voxels)
    return _as_volume(vol, batch_size, grid)


@float32_geometry
def warp_volume(volume: Tensor, cur_from_prev: Tensor, grid: VoxelGrid) -> Tensor:
    """Resample a previous frame's volume into the current frame (trilinear, zeros outside).

    Args:
        volume: (B, C, X, Y, Z) on ``grid`` in the previous (BEV-augmented) ego frame.
        cur_from_prev: (B, 4, 4) previous ego -> current ego.
    Returns:
        (B, C, X, Y, Z) in the current frame. The identity transform returns ``volume`` exactly.
    """
    b, dtype = volume.shape[0], volume.dtype
    volume = volume.to(torch.promote_types(dtype, torch.float32))  # float32 sample positions and weights
    centres = grid.centers(volume.device, volume.dtype).reshape(-1, 3)  # current-frame voxel centres
    prev_from_cur = torch.linalg.inv(cur_from_prev.to(volume.dtype))
    p = centres[None] @ prev_from_cur[:, :3, :3].transpose(1, 2) + prev_from_cur[:, None, :3, 3]
    lo, hi = grid.lower_tensor(volume.device, volume.dtype), grid.upper_tensor(volume.device, volume.dtype)
    g = ((p - lo) / (hi - lo) * 2 - 1).flip(-1).view(b, *grid.shape, 3)
    return F.grid_sample(volume, g, mode="bilinear", padding_mode="zeros", align_corners=False).to(dtype)
