"""RayIoU, as SparseOcc (Liu et al., CVPR 2024) computes it, in pure PyTorch.

For every evaluated frame, LiDAR-like rays are cast from the LiDAR origins of up to 8 frames of the
same scene (expressed in the frame's ego coordinates, kept if within ``xy_bound`` of the ego in x and
y) through both the predicted and the ground-truth volumes. A voxel is occupied when its class is not
free; each ray stops at its first occupied voxel and reports that voxel's class and the distance at
which the ray **leaves** it. Rays whose ground-truth ray hits nothing are dropped. For thresholds 1, 2
and 4 m, a ray is a true positive for class c when both hits are class c and the depths differ by less
than the threshold; IoU_c = TP / (GT_c + PRED_c - TP) with counts over the whole split, and RayIoU is
the NaN-mean over the 17 non-free classes and the three thresholds. No visibility mask is applied
(SparseOcc applies none).

The traversal reproduces SparseOcc's DVR kernel (``lib/dvr/dvr.cu``, ``render_forward``, called from
``loaders/ray_metrics.py``) step for step:

- Each ray is built in voxel units as the reference builds it: the origin ``o_v = (o - lower) /
  voxel`` and the end point ``e_v = (o + d - lower) / voxel`` (``d`` the float32 unit direction, ``o``
  float64, the voxel size a float32 number) are rounded to float32; then, in float64, the direction is
  ``(e_v - o_v)`` normalised.
- 3D-DDA (Amanatides-Woo) from voxel ``int(o_v)`` (truncation; origins must lie inside the grid, so
  this is the floor), one axis per face crossing, ties broken z first, then y, then x; the distance
  each step reports is the one travelled before the ray escapes the current voxel. Every voxel the walk
  reaches counts for the occupancy test, including the zero-length visits at edges and corners.
- The walk ends when the ray leaves the grid (or after 1,000 steps, the kernel's ``MAX_STEP``).
- Distances are stored in float32 and scaled to metres by a float32 multiply with the voxel size; the
  depth error is a float32 difference.

The only difference that remains is the last bit of a float64 norm, which nvcc may compute with a
fused multiply-add; it never changes a tie (equal components stay equal) and vanishes in the float32
rounding of the distances. For anisotropic voxels (the reference assumes cubic ones) distances are
scaled by the metric length of one unit of the voxel-unit direction.

The ray pattern is SparseOcc's ``generate_lidar_rays``: pitch angles -(pi/2 - atan(k)) for k = 1..10,
then continued with the last spacing until above 0.21 rad (nuScenes' LiDAR field of view), times 360
azimuths 1 degree apart, computed with the same numpy calls and rounded to float32.

Written by hand: SparseOcc's reference needs a CUDA extension. ``tests/metrics/test_rayiou.py`` checks
the vectorised walk here against a scalar transcription of the kernel's loop on rays that run exactly
through voxel edges and corners. :func:`radocc.ops.traverse_voxels` (exact chords, zero-length
intervals dropped) stays the renderer's traversal.
"""
from __future__ import annotations

import math
import sys

import numpy as np
import torch
from torch import Tensor

from radocc.classes import FREE, NUM_CLASSES, OCC3D_CLASSES
from radocc.ops import VoxelGrid

THRESHOLDS = (1.0, 2.0, 4.0)
MAX_STEP = 1000  # SparseOcc's dvr.cu
_DBL_MAX = sys.float_info.max


def lidar_ray_directions(azimuth_step_deg: float = 1.0, max_pitch: float = 0.21) -> Tensor:
    """(R, 3) float32 unit directions of SparseOcc's LiDAR-like ray pattern (R = 39 x 360 = 14,040 at 1 degree).

    Computed with the reference's own scalar numpy calls (same order of operations), so the float32
    directions are bit-identical to ``generate_lidar_rays``."""
    pitch = []
    for k in range(10):
        pitch.append(-(math.pi / 2 - math.atan(k + 1)))
    while pitch[-1] < max_pitch:
        delta = pitch[-1] - pitch[-2]
        pitch.append(pitch[-1] + delta)
    rays = []
    for p in pitch:
        for az in np.arange(0, 360, azimuth_step_deg):
            a = np.deg2rad(az)
            rays.append((np.cos(p) * np.cos(a), np.cos(p) * np.sin(a), np.sin(p)))
    return torch.from_numpy(np.array(rays, dtype=np.float32))


def scene_lidar_origins(records: list[dict], i: int, max_origins: int = 8, xy_bound: float = 39.0) -> Tensor:
    """LiDAR origins of the frames of record ``i``'s scene, in record ``i``'s ego frame.

    As SparseOcc's ``EgoPoseDataset``: each frame's LiDAR origin is taken into the current frame's
    LiDAR frame (rounded to float32 there), then into its ego frame (float64).

    Args:
        records: index records (``radocc prepare``) of one split; those of other scenes are ignored.
        i: the evaluated record; max_origins: keep at most this many, evenly spaced in time;
        xy_bound: keep origins with |x| and |y| below this (m).
    Returns:
        (T, 3) float64, T >= 1 (the frame's own origin is always inside).
    """
    cur = records[i]
    ego_from_lidar = np.asarray(cur["lidar"]["lidar2ego"], dtype=np.float64)
    lidar_from_global = np.linalg.inv(np.asarray(cur["lidar"]["ego2global"], dtype=np.float64) @ ego_from_lidar)
    same = sorted((r for r in records if r["scene"] == cur["scene"]), key=lambda r: r["timestamp"])
    origins = []
    for r in same:
        if r is cur:
            o = np.zeros(3, dtype=np.float32)
        else:
            global_from_r = np.asarray(r["lidar"]["ego2global"], dtype=np.float64) @ np.asarray(r["lidar"]["lidar2ego"])
            o = np.array((lidar_from_global @ global_from_r)[:3, 3], dtype=np.float32)
        pad = np.ones(4)
        pad[:3] = o
        o = ego_from_lidar[:3] @ pad
        if abs(o[0]) < xy_bound and abs(o[1]) < xy_bound:
            origins.append(o)
    if len(origins) > max_origins:
        keep = np.round(np.linspace(0, len(origins) - 1, max_origins)).astype(int)
        origins = [origins[k] for k in keep]
    return torch.tensor(np.array(origins), dtype=torch.float64)


def voxel_unit_rays(grid: VoxelGrid, origins: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
    """SparseOcc's rays in voxel units: every origin casts every direction.

    Args:
        origins: (T, 3) metres in the ego frame (float64 kept); directions: (R, 3) float32 unit vectors.
    Returns:
        o_v, e_v: (T*R, 3) float64 holding float32 values, the origin and the end point ``o + d`` in
        voxel units (origin-major: ray ``t * R + r`` is origin t, direction r).
    """
    lo = torch.tensor(grid.lower, dtype=torch.float64)
    vs = torch.tensor(grid.voxel_size, dtype=torch.float32).double()  # the reference's float32 scaler
    o = origins.double()
    e = o[:, None, :] + directions.float().double()[None]
    o_v = ((o - lo) / vs).float().double()
    e_v = ((e - lo) / vs).float().double()
    return o_v[:, None, :].expand_as(e_v).reshape(-1, 3), e_v.reshape(-1, 3)


def first_hits(volumes: list[Tensor], grid: VoxelGrid, origins: Tensor, directions: Tensor) -> tuple[Tensor, list[Tensor]]:
    """SparseOcc's DVR walk through label volumes; each ray stops at its first non-free voxel.

    Args:
        volumes: V label volumes (X, Y, Z) int (class FREE = 17 is empty); they share the rays.
        origins: (T, 3) ray origins (metres, inside the grid); directions: (R, 3) float32 unit
            directions (every origin casts all).
    Returns:
        depth: (V, T*R) float32 metres, the distance at which the ray leaves its first occupied voxel
        (inf when it hits nothing); classes: V tensors (T*R,) int64, the hit voxel's class (FREE when
        nothing is hit).
    """
    if origins.ndim != 2 or origins.shape[1] != 3 or len(origins) == 0:
        raise ValueError(f"RayIoU: origins must be (T >= 1, 3), got {tuple(origins.shape)}")
    lo, hi = grid.lower_tensor(dtype=torch.float64), grid.upper_tensor(dtype=torch.float64)
    outside = ~((origins.double() >= lo) & (origins.double() < hi)).all(1)
    if outside.any():
        raise ValueError(f"RayIoU: ray origins must lie inside the grid {grid.lower}..{grid.upper}, "
                         f"got {origins[outside][0].tolist()}")
    o_v, e_v = voxel_unit_rays(grid, origins, directions)
    r = e_v - o_v
    n = torch.sqrt(r[:, 0] * r[:, 0] + r[:, 1] * r[:, 1] + r[:, 2] * r[:, 2])
    d = r / n[:, None]
    step = torch.where(d >= 0, 1, -1)
    v = o_v.trunc().long()
    nz = d != 0
    safe = torch.where(nz, d, torch.ones_like(d))
    t_max = torch.where(nz, ((v + (step > 0).long()).double() - o_v) / safe, _DBL_MAX)
    t_delta = torch.where(nz, step.double() / safe, _DBL_MAX)
    shape = torch.tensor(grid.shape)
    strides = torch.tensor([grid.shape[1] * grid.shape[2], grid.shape[2], 1])
    flat = [vol.reshape(-1).long() for vol in volumes]
    n_rays, n_vol = o_v.shape[0], len(volumes)
    depth_v = torch.full((n_vol, n_rays), math.inf, dtype=torch.float64)
    classes = torch.full((n_vol, n_rays), FREE, dtype=torch.long)
    ids = torch.arange(n_rays)
    need = torch.ones(n_vol, n_rays, dtype=torch.bool)
    for _ in range(MAX_STEP + 1):
        if ids.numel() == 0:
            break
        inside = ((v >= 0) & (v < shape)).all(1)
        # (rays start inside the grid, so a ray outside has left it: the kernel breaks there)
        tx, ty, tz = t_max.unbind(1)
        axis = torch.where(tx < ty, torch.where(tx < tz, 0, 2), torch.where(ty < tz, 1, 2))[:, None]
        dist = t_max.gather(1, axis)[:, 0]  # distance travelled before escaping the current voxel
        f = (v.clamp(min=0) * strides).sum(1).clamp(max=grid.num_voxels - 1)
        for k in range(n_vol):
            lab = flat[k][f]
            new = inside & need[k, ids] & (lab != FREE)
            if new.any():
                w = ids[new]
                depth_v[k, w], classes[k, w] = dist[new], lab[new]
                need[k, w] = False
        v = v.scatter_add(1, axis, step.gather(1, axis))
        t_max = t_max.scatter_add(1, axis, t_delta.gather(1, axis))
        go = inside & need[:, ids].any(0)
        ids, v, t_max, t_delta, step = ids[go], v[go], t_max[go], t_delta[go], step[go]
    # float32 distances, scaled to metres by a float32 multiply, as the reference's pred_dist *= voxel
    vs = torch.tensor(grid.voxel_size, dtype=torch.float64)
    if len(set(grid.voxel_size)) == 1:
        scale = torch.tensor(grid.voxel_size[0], dtype=torch.float32)
    else:
        scale = (d * vs).norm(dim=1).float()
    depth = depth_v.float() * scale
    return depth, list(classes.unbind(0))


class RayIoU:
    """Accumulates SparseOcc's ray counts over a split; :meth:`compute` gives per-class RayIoU."""

    def __init__(self, grid: VoxelGrid, thresholds: tuple[float, ...] = THRESHOLDS, azimuth_step_deg: float = 1.0) -> None:
        self.grid, self.thresholds = grid, tuple(thresholds)
        self.directions = lidar_ray_directions(azimuth_step_deg)
        self.gt_cnt = torch.zeros(NUM_CLASSES, dtype=torch.float64)
        self.pred_cnt = torch.zeros(NUM_CLASSES, dtype=torch.float64)
        self.tp_cnt = torch.zeros(len(self.thresholds), NUM_CLASSES, dtype=torch.float64)

    def update(self, pred: Tensor, gt: Tensor, origins: Tensor) -> None:
        """pred, gt: (X, Y, Z) labels 0..17 of one frame; origins: (T, 3) in its ego frame, inside the grid."""
        if pred.shape != gt.shape or tuple(gt.shape) != tuple(self.grid.shape):
            raise ValueError(f"RayIoU: prediction {tuple(pred.shape)} and ground truth {tuple(gt.shape)} must both be "
                             f"the grid's {tuple(self.grid.shape)}")
        depth, (cls_p, cls_g) = first_hits([pred.cpu(), gt.cpu()], self.grid, origins.cpu(), self.directions)
        valid = cls_g != FREE
        cls_p, cls_g = cls_p[valid], cls_g[valid]
        err = (depth[0, valid] - depth[1, valid]).abs()  # float32; inf where the prediction hits nothing
        self.gt_cnt += torch.bincount(cls_g, minlength=NUM_CLASSES).double()
        self.pred_cnt += torch.bincount(cls_p, minlength=NUM_CLASSES).double()
        same = cls_p == cls_g
        for j, t in enumerate(self.thresholds):
            self.tp_cnt[j] += torch.bincount(cls_g[same & (err < t)], minlength=NUM_CLASSES).double()

    def all_reduce(self) -> None:
        """Sum the counts over torch.distributed ranks (no-op when not initialised)."""
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            for t in (self.gt_cnt, self.pred_cnt, self.tp_cnt):
                dist.all_reduce(t)

    def compute(self) -> dict:
        """``{"rayiou", "rayiou@1", ..., "iou": {threshold: {class: IoU %}}}`` over the 17 non-free classes."""
        denom = self.gt_cnt[None] + self.pred_cnt[None] - self.tp_cnt
        iou = torch.where(denom > 0, self.tp_cnt / denom.clamp(min=1), torch.full_like(denom, math.nan))[:, :FREE] * 100
        out = {"rayiou": float(torch.nanmean(iou)), "iou": {}}
        for j, t in enumerate(self.thresholds):
            key = f"{t:g}"
            out[f"rayiou@{key}"] = float(torch.nanmean(iou[j]))
            out["iou"][key] = {OCC3D_CLASSES[c]: float(iou[j, c]) for c in range(FREE)}
        return out
