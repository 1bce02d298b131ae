"""LiDAR + camera teacher (paper Sec. 3.2, supp. Table 3): LiDAR points scattered densely into the
voxel grid, a SECOND-style 3D encoder with a SECOND-FPN (two scales, upsampled and concatenated),
concatenation with the camera volume and a fully convolutional fusion, the same decoder."""
from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn
from torch import Tensor

from radocc.models.config import ModelConfig
from radocc.models.layers import build_decoder, conv3d_block
from radocc.models.student import CameraStudent
from radocc.ops import VoxelGrid, resize_images
from radocc.ops.voxel_pool import voxel_pool


def voxelize_points(points: list[Tensor], grid: VoxelGrid) -> Tensor:
    """Dense scatter of per-sample points (P, >=4: x, y, z, intensity[, time]) into (B, 4, X, Y, Z):
    log(1 + count), mean height within the voxel, mean intensity / 255, mean time lag."""
    vols = []
    for p in points:
        idx, inside = grid.voxel_index(p[:, :3])
        flat = grid.flat_index(idx)
        lo = grid.lower_tensor(p.device, p.dtype)
        vs = grid.size_tensor(p.device, p.dtype)
        rel_z = ((p[:, 2] - lo[2]) / vs[2]) - idx[:, 2].to(p.dtype)
        lag = p[:, 4] if p.shape[1] > 4 else torch.zeros_like(p[:, 0])
        feats = torch.stack([torch.ones_like(rel_z), rel_z, p[:, 3] / 255.0, lag], -1)
        v = voxel_pool(feats[None], flat[None], inside[None], 1, grid)[0]  # (4, X, Y, Z) sums
        cnt = v[:1].clamp(min=1)
        vols.append(torch.cat([torch.log1p(v[:1]), v[1:] / cnt], 0))
    return torch.stack(vols)


class SecondEncoder(nn.Module):
    """SECOND-style dense 3D encoder + SECOND-FPN: full and half resolution, upsampled, concatenated."""

    def __init__(self, in_channels: int, channels: int) -> None:
        super().__init__()
        self.s1 = nn.Sequential(conv3d_block(in_channels, channels), conv3d_block(channels, channels))
        self.down = nn.Sequential(nn.Conv3d(channels, channels * 2, 3, stride=2, padding=1, bias=False),
                                  nn.BatchNorm3d(channels * 2), nn.ReLU(inplace=True), conv3d_block(channels * 2, channels * 2))
        self.up = nn.Sequential(nn.ConvTranspose3d(channels * 2, channels, 2, stride=2, bias=False), nn.BatchNorm3d(channels),
                                nn.ReLU(inplace=True))
        self.out_channels = channels * 2

    def forward(self, x: Tensor) -> Tensor:
        a = self.s1(x)
        b = self.up(self.down(a))
        b = b[..., : a.shape[2], : a.shape[3], : a.shape[4]]
        if b.shape[2:] != a.shape[2:]:  # odd sizes: pad the upsampled branch
            b = nn.functional.pad(b, [0, a.shape[4] - b.shape[4], 0, a.shape[3] - b.shape[3], 0, a.shape[2] - b.shape[2]])
        return torch.cat([a, b], 1)


class FusionTeacher(nn.Module):
    """Multi-modal teacher; ``use_camera=False`` gives the LiDAR-only variant.

    ``forward(points, images=None, ...)`` returns ``logits`` and ``features`` like the student. The camera
    branch sees the images at its own ``[student] image_size``: images of another size (a student's batch
    at twice the teacher's camera resolution) are resized to it first, ``img_aug`` with them
    (:func:`radocc.ops.resize_images`); at its size they pass as they are.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        t, s = cfg.teacher, cfg.student
        self.grid = cfg.grid.build()
        self.use_camera = t.use_camera
        self.lidar = SecondEncoder(4, t.lidar_channels)
        cin = self.lidar.out_channels
        if t.use_camera:
            # the camera branch trains every stage: [student] frozen_stages is the student's alone, and so is
            # the depth_oracle diagnostic, the stereo lift and the camera-aware gates (the teacher has the LiDAR's depth)
            cam_cfg = dataclasses.replace(cfg, student=dataclasses.replace(s, depth_oracle=False, stereo=False, camera_aware=False))
            self.camera = CameraStudent(cam_cfg, frozen=False)
            self.camera.decoder = nn.Identity()  # only its volume features are used
            cin += self.camera.feature_channels
        self.fusion = nn.Sequential(conv3d_block(cin, t.fusion_channels), conv3d_block(t.fusion_channels, t.fusion_channels))
        self.decoder = build_decoder(s.decoder, t.fusion_channels, s.decoder_channels, s.decoder_blocks, s.num_classes,
                                     self.grid.shape[2])
        self.feature_channels = t.fusion_channels

    def forward(self, points: list[Tensor], images: Tensor | None = None, K=None, cam2ego=None, img_aug=None, bda=None,
                history_images=None, history_poses=None) -> dict[str, Tensor]:
        if len(points) == 0:
            raise ValueError("the teacher needs LiDAR points for every sample")
        for i, p in enumerate(points):
            if p.dim() != 2 or p.shape[1] < 4:
                raise ValueError(f"points[{i}] must be (P, >=4) x, y, z, intensity, got {tuple(p.shape)}")
        x = self.lidar(voxelize_points(points, self.grid))
        if self.use_camera:
            if images is None:
                raise ValueError("this teacher fuses cameras: pass images and camera geometry (or use_camera=false)")
            size = self.camera.image_size
            if history_images is not None:
                history_images, _ = resize_images(history_images, None, size)
            images, img_aug = resize_images(images, img_aug, size)
            cam = self.camera(images, K, cam2ego, img_aug, bda, history_images, history_poses)["features"]
            x = torch.cat([x, cam], 1)
        feats = self.fusion(x)
        return {"logits": self.decoder(feats), "features": feats}
