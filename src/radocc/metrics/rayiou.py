"""RayIoU, as SparseOcc (Liu et al., CVPR 2024) defines it, in pure PyTorch.

For every evaluated frame, LiDAR-like rays are cast from the LiDAR origins of up to 8 frames of the
same scene (expressed in the frame's ego coordinates, kept if within ``xy_bound`` of the ego in x and
y) through both the predicted and the ground-truth volumes. A voxel is occupied when its class is not
free; each ray stops at its first occupied voxel and reports that voxel's class and the distance at
which the ray enters it. Rays whose ground-truth ray hits nothing are dropped. For thresholds 1, 2 and
4 m, a ray is a true positive for class c when both hits are class c and the depths differ by less
than the threshold; IoU_c = TP / (GT_c + PRED_c - TP) with counts over the whole split, and RayIoU is
the NaN-mean over the 17 non-free classes and the three thresholds. No visibility mask is applied
(SparseOcc applies none).

The ray pattern is SparseOcc's: pitch angles -(pi/2 - atan(k)) for k = 1..10, then continued with the
last spacing until above 0.21 rad (nuScenes' LiDAR field of view), times 360 azimuths 1 degree apart.

Written by hand (no library computes it on a CPU): the traversal is :func:`radocc.ops.traverse_voxels`
(exact voxel chords), so the first hit is exact, not marched; ``tests/metrics`` checks it against a
brute-force 1 mm ray march.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from radocc.classes import FREE, NUM_CLASSES, OCC3D_CLASSES
from radocc.ops import VoxelGrid
from radocc.ops.rays import Rays
from radocc.ops.samplers import traverse_voxels

THRESHOLDS = (1.0, 2.0, 4.0)


def lidar_ray_directions(azimuth_step_deg: float = 1.0, max_pitch: float = 0.21) -> Tensor:
    """(R, 3) float32 unit directions of SparseOcc's LiDAR-like ray pattern (R = 39 x 360 = 14,040 at 1 degree)."""
    pitch = [-(math.pi / 2 - math.atan(k)) for k in range(1, 11)]
    while pitch[-1] < max_pitch:
        pitch.append(2 * pitch[-1] - pitch[-2])
    p = torch.tensor(pitch, dtype=torch.float64)[:, None]
    az = torch.deg2rad(torch.arange(0.0, 360.0, azimuth_step_deg, dtype=torch.float64))[None, :]
    d = torch.stack([torch.cos(p) * torch.cos(az), torch.cos(p) * torch.sin(az), torch.sin(p).expand(-1, az.shape[1])], -1)
    return d.reshape(-1, 3).float()


def scene_lidar_origins(records: list[dict], i: int, max_origins: int = 8, xy_bound: float = 39.0) -> Tensor:
    """LiDAR origins of the frames of record ``i``'s scene, in record ``i``'s ego frame.

    Args:
        records: index records (``radocc prepare``) of one split; those of other scenes are ignored.
        i: the evaluated record; max_origins: keep at most this many, evenly spaced in time;
        xy_bound: keep origins with |x| and |y| below this (m).
    Returns:
        (T, 3) float32, T >= 1 (the frame's own origin is always inside).
    """
    cur = records[i]
    e2g_inv = np.linalg.inv(np.asarray(cur["lidar"]["ego2global"], dtype=np.float64))
    same = sorted((r for r in records if r["scene"] == cur["scene"]), key=lambda r: r["timestamp"])
    origins = []
    for r in same:
        T = e2g_inv @ np.asarray(r["lidar"]["ego2global"]) @ np.asarray(r["lidar"]["lidar2ego"])
        o = T[:3, 3]
        if abs(o[0]) < xy_bound and abs(o[1]) < xy_bound:
            origins.append(o)
    if len(origins) > max_origins:
        keep = np.round(np.linspace(0, len(origins) - 1, max_origins)).astype(int)
        origins = [origins[k] for k in keep]
    return torch.tensor(np.array(origins), dtype=torch.float32)


def first_hits(volumes: list[Tensor], grid: VoxelGrid, origins: Tensor, directions: Tensor,
               chunk: int = 8192) -> tuple[Tensor, list[Tensor]]:
    """Cast rays through label volumes; each ray stops at its first non-free voxel.

    Args:
        volumes: V label volumes (X, Y, Z) int (class FREE = 17 is empty); they share the rays.
        origins: (T, 3) ray origins; directions: (R, 3) unit directions (every origin casts all).
    Returns:
        depth: (V, T*R) float, distance at which the ray enters its first occupied voxel
        (inf when it hits nothing); classes: V tensors (T*R,) int64, the hit voxel's class
        (FREE when nothing is hit).
    """
    o = origins.double().repeat_interleave(directions.shape[0], 0)
    d = directions.double().repeat(origins.shape[0], 1)
    n = o.shape[0]
    flat = [v.reshape(-1).long() for v in volumes]
    depth = torch.full((len(volumes), n), math.inf, dtype=torch.float64)
    classes = [torch.full((n,), FREE, dtype=torch.long) for _ in volumes]
    for c0 in range(0, n, chunk):
        c1 = min(n, c0 + chunk)
        rays = Rays(o[c0:c1], d[c0:c1], torch.zeros(c1 - c0, dtype=torch.long), torch.full((c1 - c0,), -1))
        s = traverse_voxels(rays, grid)
        pos = torch.arange(s.num_samples)
        for v, lab in enumerate(flat):
            lab_s = lab[s.index]
            occ = lab_s != FREE
            first = torch.full((c1 - c0,), s.num_samples, dtype=torch.long)
            first.scatter_reduce_(0, s.ray_indices[occ], pos[occ], reduce="amin")
            hit = first < s.num_samples
            f = first[hit]
            depth[v, c0:c1][hit] = s.t_starts[f]
            classes[v][c0:c1][hit] = lab_s[f]
    return depth, classes


class RayIoU:
    """Accumulates SparseOcc's ray counts over a split; :meth:`compute` gives per-class RayIoU."""

    def __init__(self, grid: VoxelGrid, thresholds: tuple[float, ...] = THRESHOLDS, azimuth_step_deg: float = 1.0) -> None:
        self.grid, self.thresholds = grid, tuple(thresholds)
        self.directions = lidar_ray_directions(azimuth_step_deg)
        self.gt_cnt = torch.zeros(NUM_CLASSES, dtype=torch.float64)
        self.pred_cnt = torch.zeros(NUM_CLASSES, dtype=torch.float64)
        self.tp_cnt = torch.zeros(len(self.thresholds), NUM_CLASSES, dtype=torch.float64)

    def update(self, pred: Tensor, gt: Tensor, origins: Tensor) -> None:
        """pred, gt: (X, Y, Z) labels 0..17 of one frame; origins: (T, 3) in its ego frame."""
        if pred.shape != gt.shape or tuple(gt.shape) != tuple(self.grid.shape):
            raise ValueError(f"RayIoU: prediction {tuple(pred.shape)} and ground truth {tuple(gt.shape)} must both be "
                             f"the grid's {tuple(self.grid.shape)}")
        if origins.ndim != 2 or origins.shape[1] != 3 or len(origins) == 0:
            raise ValueError(f"RayIoU: origins must be (T >= 1, 3), got {tuple(origins.shape)}")
        depth, (cls_p, cls_g) = first_hits([pred.cpu(), gt.cpu()], self.grid, origins.cpu(), self.directions)
        valid = cls_g != FREE
        cls_p, cls_g = cls_p[valid], cls_g[valid]
        err = (depth[0, valid] - depth[1, valid]).abs()  # inf where the prediction hits nothing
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
