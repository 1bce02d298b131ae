"""Which voxels a set of cameras sees: the voxels whose centre projects into a view's augmented image.

A student trained on a subset of its cameras each step (``[train] cameras_per_step``) gets image features
only in those cameras' frustums; its occupancy loss is restricted to the voxels this mask marks, so it is
not taught that what no chosen camera sees is free.
"""
from __future__ import annotations

import torch
from torch import Tensor

from radocc.ops.depth import in_image, project_points
from radocc.ops.grid import VoxelGrid, float32_geometry

__all__ = ["voxels_in_view"]


@float32_geometry
def voxels_in_view(grid: VoxelGrid, K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor | None,
                   image_hw: tuple[int, int], min_depth: float = 0.0) -> Tensor:
    """Voxels whose centre lies in front of a camera (z-depth > ``min_depth``) and projects inside its
    augmented image, for any of the given cameras.

    Args:
        grid: the voxel grid (its centres are in the BEV-augmented ego frame, as the labels are).
        K: (B, N, 3, 3) intrinsics; cam2ego: (B, N, 4, 4); img_aug: (B, N, 3, 3) original -> augmented
            image pixels; bda: (B, 4, 4) ego -> BEV-augmented ego, or None (identity).
        image_hw: (H, W) of the augmented images; a pixel (u, v) is inside when 0 <= u < W and 0 <= v < H.
        min_depth: metres; a centre at z-depth <= this is not seen.
    Returns:
        (B, X, Y, Z) bool.
    """
    if K.dim() != 4 or cam2ego.dim() != 4 or img_aug.dim() != 4:
        raise ValueError(f"K, cam2ego and img_aug must be (B, N, ...), got {tuple(K.shape)}, {tuple(cam2ego.shape)}, "
                         f"{tuple(img_aug.shape)}")
    centres = grid.centers(device=K.device, dtype=K.dtype).reshape(-1, 3)
    out = []
    for b in range(K.shape[0]):
        uv, z = project_points(centres, K[b], cam2ego[b], img_aug[b], None if bda is None else bda[b])
        out.append(in_image(uv, z, image_hw, min_depth).any(0).reshape(grid.shape))
    return torch.stack(out)
