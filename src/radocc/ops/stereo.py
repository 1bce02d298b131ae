"""Temporal plane-sweep stereo for the LSS lift (BEVStereo / SOLOFusion's short-term matching): each
feature pixel of the current frame, placed at each depth bin, is projected into the same camera one
keyframe earlier; the similarity of the features there scores the bin.

Pure tensor functions: the geometry (where each hypothesis lands) and the cost (how well it matches).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from radocc.ops.grid import float32_geometry
from radocc.ops.voxel_pool import frustum_points

__all__ = ["plane_sweep_grid", "plane_sweep_cost"]


@float32_geometry
def plane_sweep_grid(K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor, cur_from_prev: Tensor,
                     feat_hw: tuple[int, int], image_hw: tuple[int, int], depths: Tensor,
                     min_depth: float = 0.1) -> tuple[Tensor, Tensor]:
    """Where every (depth bin, feature pixel) hypothesis of the current frame lands in the previous one.

    Both frames share the rig (``K``, ``cam2ego``) and the image augmentation ``img_aug`` (as the data
    set draws them for history frames); a view is matched against the same camera only.

    Args:
        K: (B, N, 3, 3); cam2ego: (B, N, 4, 4); img_aug: (B, N, 3, 3); bda: (B, 4, 4).
        cur_from_prev: (B, 4, 4) the previous keyframe's (BEV-augmented) ego frame -> the current one's
            (the data set's ``history_poses[:, j]``).
        feat_hw: (h, w) of both feature maps; image_hw: (H, W) of the augmented images.
        depths: (D,) z-depths of the bins (current camera frame), metres.
        min_depth: hypotheses closer than this to the previous camera are invalid.
    Returns:
        grid: (B, N, D, h, w, 2) ``grid_sample`` coordinates (``align_corners=False``) in the previous
            frame's feature map of the same view: x, y in [-1, 1] inside the image.
        valid: (B, N, D, h, w) bool, the hypothesis lies in front of the previous camera and inside its image.
    """
    h, w = feat_hw
    H, W = image_hw
    pts = frustum_points(K, cam2ego, img_aug, bda, feat_hw, image_hw, depths)  # (B, N, D, h, w, 3) current ego
    prev_from_cur = torch.linalg.inv(cur_from_prev)  # (B, 4, 4)
    # current (augmented) ego -> previous (augmented) ego -> previous ego -> camera -> augmented pixel
    ego2cam = torch.linalg.inv(bda[:, None] @ cam2ego) @ prev_from_cur[:, None]  # (B, N, 4, 4)
    pc = torch.einsum("bnij,bndhwj->bndhwi", ego2cam[..., :3, :3], pts) + ego2cam[:, :, None, None, None, :3, 3]
    pix = torch.einsum("bnij,bndhwj->bndhwi", img_aug @ K, pc)
    z = pc[..., 2]
    uv = pix[..., :2] / pix[..., 2:3].clamp(min=1e-6)
    grid = torch.stack([uv[..., 0] / W * 2 - 1, uv[..., 1] / H * 2 - 1], -1)
    valid = (z > min_depth) & (grid.abs() <= 1).all(-1)
    return grid, valid


def plane_sweep_cost(cur: Tensor, prev: Tensor, grid: Tensor, valid: Tensor) -> Tensor:
    """Cosine similarity of each current feature with the previous frame's feature at each hypothesis.

    Args:
        cur: (M, C, h, w) current features; prev: (M, C, h', w') the previous frame's (M = B * N views).
        grid: (M, D, h, w, 2) and valid: (M, D, h, w), from :func:`plane_sweep_grid` (flattened over B, N).
    Returns:
        (M, D, h, w) in [-1, 1]; 0 where ``valid`` is False. Differentiable in ``cur`` and ``prev``
        (bilinear sampling, zero padding).
    """
    m, c, h, w = cur.shape
    d = grid.shape[1]
    if grid.shape[:1] + grid.shape[2:4] != (m, h, w) or valid.shape != grid.shape[:-1]:
        raise ValueError(f"grid {tuple(grid.shape)} and valid {tuple(valid.shape)} do not match features {tuple(cur.shape)}")
    cur = F.normalize(cur, dim=1)
    prev = F.normalize(prev, dim=1)
    sampled = F.grid_sample(prev, grid.reshape(m, d * h, w, 2).to(prev.dtype), mode="bilinear",
                            padding_mode="zeros", align_corners=False).view(m, c, d, h, w)
    cost = (sampled * cur[:, :, None]).sum(1)
    return torch.where(valid, cost, torch.zeros_like(cost))
