"""LiDAR depth targets for a camera's depth distribution (BEVDet/BEVDepth depth supervision).

The LSS student predicts, per feature pixel, a softmax over depth bins. BEVDet-occ (the paper's
baseline, ``loss_depth_weight = 0.05``) supervises it with the LiDAR points projected into each view:
the nearest point inside each feature pixel's patch gives that pixel's depth, and its bin is the
target. These functions make those targets from points already in the (BEV-augmented) ego frame.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from radocc.ops.grid import float32_geometry

__all__ = ["project_points", "in_image", "depth_map_from_points", "pixel_maps_from_points", "depth_bin_index", "patch_depth_bins"]


@float32_geometry
def project_points(points: Tensor, K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor | None = None
                   ) -> tuple[Tensor, Tensor]:
    """Project ego points into every view's augmented image.

    Args:
        points: (P, 3) in the BEV-augmented ego frame (the frame ``bda`` maps the ego frame to).
        K: (N, 3, 3) intrinsics; cam2ego: (N, 4, 4); img_aug: (N, 3, 3) image augmentation acting on
            homogeneous pixel coordinates; bda: (4, 4) or None (identity).
    Returns:
        uv: (N, P, 2) augmented-image pixel coordinates (x right, y down; a pixel's centre at +0.5).
        z: (N, P) camera-frame depth in metres (<= 0 behind the camera).
    """
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {tuple(points.shape)}")
    p = points
    if bda is not None:
        p = (p - bda[:3, 3]) @ torch.linalg.inv(bda[:3, :3]).T
    ego2cam = torch.linalg.inv(cam2ego)  # (N, 4, 4)
    pc = torch.einsum("nij,pj->npi", ego2cam[:, :3, :3], p) + ego2cam[:, None, :3, 3]  # (N, P, 3)
    z = pc[..., 2]
    pix = torch.einsum("nij,npj->npi", img_aug @ K, pc)  # (N, P, 3), homogeneous
    uv = pix[..., :2] / pix[..., 2:3].clamp(min=1e-6)
    return uv, z


def in_image(uv: Tensor, z: Tensor, image_hw: tuple[int, int], min_depth: float = 0.0) -> Tensor:
    """Whether each projected point (:func:`project_points`' ``uv``, ``z``) lies in front of its camera
    (z-depth > ``min_depth``) and inside its (H, W) image: 0 <= u < W and 0 <= v < H."""
    H, W = image_hw
    return (z > min_depth) & (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)


def _patch_index(uv: Tensor, z: Tensor, image_hw: tuple[int, int], feat_hw: tuple[int, int], min_depth: float
                 ) -> tuple[Tensor, Tensor]:
    """(N, P) flat index view * h * w + row * w + col of each projected point's patch, and whether it counts."""
    H, W = image_hw
    h, w = feat_hw
    col = torch.floor(uv[..., 0] * (w / W)).long()
    row = torch.floor(uv[..., 1] * (h / H)).long()
    ok = in_image(uv, z, image_hw, min_depth)
    view = torch.arange(uv.shape[0], device=uv.device)[:, None].expand_as(col)
    return view * h * w + row.clamp(0, h - 1) * w + col.clamp(0, w - 1), ok


def _nearest_depth(flat: Tensor, ok: Tensor, z: Tensor, size: int) -> Tensor:
    out = torch.full((size,), float("inf"), dtype=z.dtype, device=z.device)
    return out.scatter_reduce(0, flat[ok], z[ok], reduce="amin", include_self=True)


def depth_map_from_points(points: Tensor, K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor | None,
                          image_hw: tuple[int, int], feat_hw: tuple[int, int], min_depth: float = 1e-3) -> Tensor:
    """Per feature pixel, the depth of the nearest point that projects into its patch of the image.

    Args:
        points, K, cam2ego, img_aug, bda: as in :func:`project_points`.
        image_hw: (H, W) of the augmented image; feat_hw: (h, w) of the feature map (a feature pixel
            covers an (H / h) x (W / w) patch; ``feat_hw = image_hw`` gives one value per pixel).
        min_depth: points nearer than this (or behind the camera) are dropped.
    Returns:
        (N, h, w) depth in metres, 0 where no point falls.
    """
    h, w = feat_hw
    uv, z = project_points(points, K, cam2ego, img_aug, bda)
    flat, ok = _patch_index(uv, z, image_hw, feat_hw, min_depth)
    out = _nearest_depth(flat, ok, z, K.shape[0] * h * w)
    return torch.where(torch.isinf(out), torch.zeros_like(out), out).view(K.shape[0], h, w)


def pixel_maps_from_points(points: Tensor, labels: Tensor, K: Tensor, cam2ego: Tensor, img_aug: Tensor,
                           bda: Tensor | None, image_hw: tuple[int, int], min_depth: float = 1e-3,
                           feat_hw: tuple[int, int] | None = None) -> tuple[Tensor, Tensor]:
    """Per image pixel (or feature pixel), the z-depth and the label of the nearest point that projects into it.

    Args:
        points: (P, 3) and labels: (P,) int; the rest as in :func:`depth_map_from_points`.
        feat_hw: (h, w) to map patches of a feature map as :func:`depth_map_from_points` does
            (None = the image's pixels).
    Returns:
        depth: (N, h, w) metres, 0 where no point falls; label: (N, h, w) int64, the nearest point's
        label (the largest among points at exactly that depth), 0 where no point falls; (h, w) =
        ``feat_hw`` or ``image_hw``.
    """
    if labels.shape != points.shape[:1]:
        raise ValueError(f"labels must be (P,) = ({points.shape[0]},), got {tuple(labels.shape)}")
    H, W = feat_hw or image_hw
    uv, z = project_points(points, K, cam2ego, img_aug, bda)
    flat, ok = _patch_index(uv, z, image_hw, (H, W), min_depth)
    size = K.shape[0] * H * W
    nearest = _nearest_depth(flat, ok, z, size)
    win = ok & (z == nearest[flat])
    lab = torch.zeros(size, dtype=torch.long, device=z.device)
    lab = lab.scatter_reduce(0, flat[win], labels.long().expand_as(z)[win], reduce="amax", include_self=True)
    depth = torch.where(torch.isinf(nearest), torch.zeros_like(nearest), nearest)
    return depth.view(K.shape[0], H, W), lab.view(K.shape[0], H, W)


def depth_bin_index(depth: Tensor, depth_min: float, depth_max: float, depth_step: float) -> Tensor:
    """Bin of each depth among ``arange(depth_min, depth_max, depth_step)``; -1 where none.

    Bin k holds depths in [depth_min + k * step, depth_min + (k + 1) * step) (BEVDet's convention: the
    frustum point of bin k sits at its near edge). Depth 0 (no point) and depths outside the range are -1.
    """
    num = len(torch.arange(depth_min, depth_max, depth_step))
    k = torch.floor((depth - depth_min) / depth_step).long()
    valid = (depth > 0) & (k >= 0) & (k < num)
    return torch.where(valid, k, torch.full_like(k, -1))


def patch_depth_bins(depth: Tensor, feat_hw: tuple[int, int], depth_min: float, depth_max: float,
                     depth_step: float) -> Tensor:
    """Per feature pixel of a lift, the depth bin of the nearest surface in its patch of a dense z-depth map,
    as :func:`depth_map_from_points` takes the nearest LiDAR return in it.

    Args:
        depth: (B, H, W) z-depth in metres (inf = sky, 0 = outside the image).
        feat_hw: (h, w) of the lift's features; each takes the (ceil(H / h), ceil(W / w)) patch at its place
            (the last row / column of patches may be cut by the image's edge).
    Returns:
        (B, h, w) int64 bins of ``arange(depth_min, depth_max, depth_step)``; -1 where no pixel of the patch
        has a surface in that range.
    """
    h, w = feat_hw
    kh, kw = -(-depth.shape[-2] // h), -(-depth.shape[-1] // w)
    inside = (depth >= depth_min) & (depth < depth_max)
    near = -F.max_pool2d(-torch.where(inside, depth, torch.inf)[:, None], (kh, kw), ceil_mode=True)[:, 0]
    if tuple(near.shape[-2:]) != (h, w):
        raise ValueError(f"a {tuple(depth.shape[-2:])} depth map does not tile into the lift's {feat_hw} feature pixels")
    return depth_bin_index(torch.where(torch.isfinite(near), near, 0.0), depth_min, depth_max, depth_step)
