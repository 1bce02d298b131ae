"""Camera-only student (paper Sec. 3.2): image backbone, FPN, LSS view transform, temporal fusion,
3D encoder, occupancy decoder."""
from __future__ import annotations

import torch
import torch.nn as nn
from torch import Tensor

from radocc.models.config import ModelConfig
from radocc.models.layers import FPNNeck, ImageBackbone, build_decoder, conv3d_block
from radocc.ops import VoxelGrid
from radocc.ops.stereo import plane_sweep_cost, plane_sweep_grid
from radocc.ops.voxel_pool import frustum_points, voxel_pool, voxel_pool_index, voxel_pool_outer, warp_volume


def depth_evidence(depth: Tensor) -> Tensor:
    """Where each frustum ray ends, passes and is hidden, from its depth distribution.

    Args:
        depth: (M, D, ...) probabilities over the D depth bins (dim 1), summing to 1.
    Returns:
        (M, 3, D, ...): p(d) (the ray ends in bin d), P(D > d) (it passes bin d: free-space
        evidence) and P(D < d) (bin d lies behind where it ends); the three sum to 1 at every bin.
        Differentiable (a cumulative sum).
    """
    cum = torch.cumsum(depth, 1)
    return torch.stack([depth, 1.0 - cum, cum - depth], 1)


CAMERA_INPUTS = 27


def camera_aware_input(K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor, image_hw: tuple[int, int]) -> Tensor:
    """BEVDepth's per-view camera vector: K (B, N, 3, 3), cam2ego (B, N, 4, 4), img_aug (B, N, 3, 3),
    bda (B, 4, 4), the input images' (H, W) -> (B, N, 27): fx / W, fy / H, cx / W, cy / H; the image
    augmentation's 2 x 3 block row by row, its translations divided by W and H; the BEV augmentation's
    entries (0, 0), (0, 1), (1, 0), (1, 1), (2, 2); cam2ego's 3 x 4 block row by row (metres).

    BEVDepth batch-normalises the raw vector instead. With one sample a step, as here, a batch's six views
    share their BEV flip, so its batch variance is 0 and training never sees it, while evaluation with the
    running statistics divides the flip's +-1 by sqrt(eps) (this student's first run: 17.93 mIoU, 23.06
    with the batch statistics). Fixed scales put every entry near [-1, 1] for any batch size."""
    b, n = K.shape[:2]
    h, w = image_hw
    bda = bda[:, None].expand(b, n, 4, 4)
    parts = [K[..., 0, 0] / w, K[..., 1, 1] / h, K[..., 0, 2] / w, K[..., 1, 2] / h]
    parts += [img_aug[..., 0, 0], img_aug[..., 0, 1], img_aug[..., 0, 2] / w,
              img_aug[..., 1, 0], img_aug[..., 1, 1], img_aug[..., 1, 2] / h]
    parts += [bda[..., i, j] for i, j in ((0, 0), (0, 1), (1, 0), (1, 1), (2, 2))]
    return torch.cat([torch.stack(parts, -1), cam2ego[..., :3, :].reshape(b, n, 12)], -1)


class CameraGate(nn.Module):
    """BEVDepth's camera-aware squeeze-excitation: an MLP of the camera vector (M, 27) to a gate per channel
    on features (M, C, h, w), ``x * 2 sigmoid(expand(relu(reduce(mlp(cam)))))``. The factor 2 and the zero
    ``expand`` make the gate exactly 1 at initialisation (BEVDepth's is ``sigmoid``, 0.5 on average)."""

    def __init__(self, channels: int, inputs: int = CAMERA_INPUTS) -> None:
        super().__init__()
        expand = nn.Linear(channels, channels)
        nn.init.zeros_(expand.weight)
        nn.init.zeros_(expand.bias)
        self.net = nn.Sequential(nn.Linear(inputs, channels), nn.ReLU(inplace=True), nn.Linear(channels, channels),
                                 nn.Linear(channels, channels), nn.ReLU(inplace=True), expand)

    def forward(self, x: Tensor, cam: Tensor) -> Tensor:
        w = self.net[0].weight
        return x * (2.0 * torch.sigmoid(self.net(cam.to(w.dtype))))[..., None, None].to(x.dtype)


class LSSViewTransform(nn.Module):
    """Per-pixel depth distribution (softmax over bins) x context features, pooled into voxels.

    With ``evidence=True`` each frustum point also carries its :func:`depth_evidence` (3 channels),
    pooled like the features and then taken as ``log1p`` of the sums: per voxel, how much of the
    rays through it end there, pass it and are hidden by then. The p(d)-weighted features alone leave
    a weak voxel ambiguous (free space in front of a surface, or a place no ray reaches).

    With ``stereo=True`` the depth logits also take a branch on the plane-sweep cost against the previous
    keyframe's features (:mod:`radocc.ops.stereo`), concatenated with the features; ``forward`` then needs
    ``stereo_feats`` and ``cur_from_prev``. ``match_channels``: the channels of the features it matches
    (default ``in_channels``: the lift's own).

    With ``camera_aware=True`` (BEVDepth's DepthNet) the features that give the context and the depth logits
    are each gated by a :class:`CameraGate` of the view's :func:`camera_aware_input`; ``lift`` then needs
    ``cam`` and ``forward`` computes it from the geometry it gets.
    """

    def __init__(self, in_channels: int, context_channels: int, depths: Tensor, grid: VoxelGrid,
                 depth_blocks: int = 0, evidence: bool = False, aspp: bool = False, stereo: bool = False,
                 match_channels: int | None = None, camera_aware: bool = False) -> None:
        super().__init__()
        self.register_buffer("depths", depths, persistent=False)
        self.net = nn.Conv2d(in_channels, len(depths) + context_channels, 1)
        self.depth_branch = None
        if aspp and depth_blocks < 1:
            raise ValueError("[student] depth_aspp ends the depth branch: set depth_blocks >= 1")
        if camera_aware and depth_blocks < 1:
            raise ValueError("[student] camera_aware gates the depth branch's input: set depth_blocks >= 1")
        if depth_blocks > 0:
            layers = []
            for _ in range(depth_blocks):
                layers += [nn.Conv2d(in_channels, in_channels, 3, padding=1, bias=False), nn.BatchNorm2d(in_channels),
                           nn.ReLU(inplace=True)]
            if aspp:
                from torchvision.models.segmentation.deeplabv3 import ASPP

                layers.append(ASPP(in_channels, [1, 3, 6], in_channels))
            last = nn.Conv2d(in_channels, len(depths), 1)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
            self.depth_branch = nn.Sequential(*layers, last)
        self.match = self.stereo_branch = None
        if stereo:
            d, cm = len(depths), max(1, in_channels // 2)
            self.match = nn.Conv2d(match_channels or in_channels, cm, 1)
            last = nn.Conv2d(in_channels, d, 1)
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)
            self.stereo_branch = nn.Sequential(nn.Conv2d(d + in_channels, in_channels, 3, padding=1, bias=False),
                                               nn.BatchNorm2d(in_channels), nn.ReLU(inplace=True), last)
        self.stereo = stereo
        self.camera_aware, self.context_gate, self.depth_gate = camera_aware, None, None
        if camera_aware:
            self.context_gate, self.depth_gate = CameraGate(in_channels), CameraGate(in_channels)
        self.c, self.grid, self.evidence = context_channels, grid, evidence
        self.out_channels = context_channels + (3 if evidence else 0)

    def _depth_and_context(self, f: Tensor, cost: Tensor | None, cam: Tensor | None) -> tuple[Tensor, Tensor]:
        """Features (M, C_in, h, w) -> the predicted depth probabilities (M, D, h, w) and the context
        features (M, context_channels, h, w); ``cost`` and ``cam`` as in :meth:`lift`."""
        if self.stereo != (cost is not None):
            raise ValueError("a stereo lift takes the plane-sweep cost and other lifts none")
        if self.camera_aware != (cam is not None):
            raise ValueError("a camera-aware lift takes the camera vector (camera_aware_input) and other lifts none")
        fd = f
        if cam is not None:
            f, fd = self.context_gate(f, cam), self.depth_gate(f, cam)
        x = self.net(f)
        d = len(self.depths)
        logits = x[:, :d]
        if self.depth_branch is not None:
            logits = logits + self.depth_branch(fd)
        if cost is not None:
            logits = logits + self.stereo_branch(torch.cat([cost.to(f.dtype), f], 1))
        return logits.softmax(1), x[:, d:]

    def depth_distribution(self, f: Tensor) -> Tensor:
        """Features (M, C_in, h, w) -> the depth probabilities (M, D, h, w) of a single-image lift (neither
        stereo nor camera-aware), without lifting the features: what ``radocc pretrain``'s lift depth head
        trains."""
        return self._depth_and_context(f, None, None)[0]

    def lift(self, f: Tensor, depth_bins: Tensor | None = None, cost: Tensor | None = None,
             cam: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Features (M, C_in, h, w) -> depth probabilities (M, D, h, w) and the frustum points' values
        (M, D, h, w, out_channels), before pooling (the export path pools them its own way).

        ``depth_bins`` (M, h, w) int64 (-1 = none), the depth oracle's: where a bin is given, the features
        are lifted with its one-hot distribution instead of the predicted one. The returned depth
        probabilities stay the predicted ones (what the depth loss supervises).

        ``cost`` (M, D, h, w), the stereo lift's plane-sweep cost (:func:`radocc.ops.stereo.plane_sweep_cost`):
        required with ``stereo`` and refused without it.

        ``cam`` (M, 27), each view's :func:`camera_aware_input`: required with ``camera_aware`` and refused
        without it."""
        depth, used, context = self._lift_factors(f, depth_bins, cost, cam)
        lifted = used[:, None] * context[:, :, None]  # (M, C, D, h, w)
        if self.evidence:
            lifted = torch.cat([lifted, depth_evidence(used)], 1)
        return depth, lifted.permute(0, 2, 3, 4, 1)

    def _lift_factors(self, f: Tensor, depth_bins: Tensor | None, cost: Tensor | None,
                      cam: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """The two factors of :meth:`lift`'s outer product: the predicted depth probabilities (M, D, h, w), the
        ones lifted with (the oracle's one-hot bins where given) and the context (M, C, h, w)."""
        depth, context = self._depth_and_context(f, cost, cam)
        used = depth
        if depth_bins is not None:
            onehot = nn.functional.one_hot(depth_bins.clamp(min=0), len(self.depths)).movedim(-1, 1).to(depth.dtype)
            used = torch.where((depth_bins >= 0)[:, None], onehot, depth)
        return depth, used, context

    def finish(self, vol: Tensor) -> Tensor:
        """The pooled sums (B, out_channels, X, Y, Z) as the volume the encoder takes: ``log1p`` of the
        evidence channels (their sums grow with the number of rays through a voxel), features as pooled."""
        if not self.evidence:
            return vol
        return torch.cat([vol[:, : self.c], torch.log1p(vol[:, self.c :])], 1)

    def forward(self, feats: Tensor, K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor,
                image_hw: tuple[int, int], depth_bins: Tensor | None = None,
                stereo_feats: tuple[Tensor, Tensor] | None = None, cur_from_prev: Tensor | None = None
                ) -> tuple[Tensor, Tensor]:
        """feats (B, N, C, h, w) -> volume (B, out_channels, X, Y, Z) and depth probabilities (B, N, D, h, w);
        ``depth_bins`` (B, N, h, w): see :meth:`lift`. A stereo lift's: ``stereo_feats``, the features it
        matches of the current and the previous keyframe, each (B, N, C', k h, k w) for an integer k >= 1
        (the cost is computed at k h x k w and averaged over each k x k patch), and ``cur_from_prev``
        (B, 4, 4), the previous keyframe's ego pose in the current ego frame."""
        b, n, c, h, w = feats.shape
        if depth_bins is not None and tuple(depth_bins.shape) != (b, n, h, w):
            raise ValueError(f"depth_bins has shape {tuple(depth_bins.shape)}, the lift's feature map {(b, n, h, w)}")
        cost = None
        if self.stereo:
            if stereo_feats is None or cur_from_prev is None:
                raise ValueError("a stereo lift needs the previous keyframe's features and pose")
            cur, prev = stereo_feats
            kh, kw = cur.shape[-2] // h, cur.shape[-1] // w
            if cur.shape != prev.shape or cur.shape[:2] != (b, n) or kh < 1 or kh != kw or cur.shape[-2:] != (kh * h, kw * w):
                raise ValueError(f"stereo features {tuple(cur.shape)} and {tuple(prev.shape)} must be alike and "
                                 f"an integer multiple of the lift's {(b, n, c, h, w)}")
            with torch.no_grad():
                grid, valid = plane_sweep_grid(K, cam2ego, img_aug, bda, cur_from_prev, (kh * h, kw * w), image_hw,
                                               self.depths)
            cost = plane_sweep_cost(self.match(cur.flatten(0, 1)), self.match(prev.flatten(0, 1)), grid.flatten(0, 1),
                                    valid.flatten(0, 1))
            if kh > 1:
                cost = nn.functional.avg_pool2d(cost, kh)
        cam = camera_aware_input(K, cam2ego, img_aug, bda, image_hw).flatten(0, 1) if self.camera_aware else None
        bins = None if depth_bins is None else depth_bins.flatten(0, 1)
        with torch.no_grad():
            pts = frustum_points(K, cam2ego, img_aug, bda, (h, w), image_hw, self.depths)
            index, inside = voxel_pool_index(pts, self.grid)
        if self.evidence:  # the evidence channels are no outer product: pool the formed frustum features
            depth, lifted = self.lift(feats.flatten(0, 1), bins, cost, cam)
            lifted = lifted.view(b, n, len(self.depths), h, w, self.out_channels)
            return self.finish(voxel_pool(lifted, index, inside, b, self.grid)), depth.view(b, n, -1, h, w)
        depth, used, context = self._lift_factors(feats.flatten(0, 1), bins, cost, cam)
        vol = voxel_pool_outer(used.view(b, n, *used.shape[1:]), context.view(b, n, *context.shape[1:]), index, inside,
                               b, self.grid)
        return vol, depth.view(b, n, -1, h, w)


def lift_feature_shape(image_hw: tuple[int, int], lift_upsample: int = 1, stride: int = 16) -> tuple[int, int]:
    """(h, w) of the feature map the LSS lift casts its rays from: the neck's stride (rounded up, as
    the backbone's strided convolutions do), times ``lift_upsample``."""
    h, w = image_hw
    return -(-h // stride) * lift_upsample, -(-w // stride) * lift_upsample


def upsample_for_lift(f: Tensor, factor: int) -> Tensor:
    """The neck's features (M, C, h, w) upsampled bilinearly by ``[student] lift_upsample`` (unchanged at 1)."""
    if factor > 1:
        f = nn.functional.interpolate(f, scale_factor=factor, mode="bilinear", align_corners=False)
    return f


def lift_from_config(s, grid: VoxelGrid, match_channels: int | None = None) -> LSSViewTransform:
    """The :class:`LSSViewTransform` of a [student] table ``s`` (a :class:`~radocc.models.config.StudentConfig`)
    on the neck's features: the student's ``view``, and the lift depth head of ``radocc pretrain``
    (``[pretrain] lift_depth_weight``), so the weights of the one load into the other key for key."""
    depths = torch.arange(s.depth_min, s.depth_max, s.depth_step)
    return LSSViewTransform(s.neck_channels, s.context_channels, depths, grid, s.depth_blocks, s.lift_evidence,
                            s.depth_aspp, s.stereo, match_channels, s.camera_aware)


class CameraStudent(nn.Module):
    """Camera-only occupancy model. ``forward`` takes images and camera geometry only (no LiDAR).

    Returns a dict: ``logits`` (B, C+1, X, Y, Z), ``features`` (B, F, X, Y, Z) (the volume used by
    feature KD), ``depth`` (B, N, D, h, w). ``frozen=False`` trains every backbone stage whatever
    ``[student] frozen_stages`` says (the teacher's camera branch).
    """

    def __init__(self, cfg: ModelConfig, frozen: bool = True) -> None:
        super().__init__()
        s = cfg.student
        self.cfg, self.grid = cfg, cfg.grid.build()
        self.image_size = tuple(s.image_size)
        if s.neck_stride not in (8, 16):
            raise ValueError(f"[student] neck_stride must be 8 or 16, got {s.neck_stride}")
        self.feature_stride = s.neck_stride
        self.backbone = ImageBackbone.for_student(s, frozen=frozen)
        self.neck = FPNNeck(self.backbone.out_channels, s.neck_channels, s.channels_last)
        if s.depth_blocks < 0:
            raise ValueError(f"[student] depth_blocks must be >= 0, got {s.depth_blocks}")
        if s.stereo and s.history:
            raise ValueError("[student] stereo with history > 0 is not supported: the history frames would need "
                             "their own previous keyframes")
        if s.stereo_features not in ("neck", "c2"):
            raise ValueError(f"[student] stereo_features must be 'neck' or 'c2', got {s.stereo_features!r}")
        self.stereo_c2 = s.stereo and s.stereo_features == "c2"
        if self.stereo_c2 and self.backbone.c2_channels is None:
            raise ValueError("[student] stereo_features = 'c2' needs a ResNet backbone")
        self.view = lift_from_config(s, self.grid, self.backbone.c2_channels if self.stereo_c2 else None)
        self.history, self.depth_oracle, self.stereo = s.history, s.depth_oracle, s.stereo
        if s.lift_upsample < 1:
            raise ValueError(f"[student] lift_upsample must be >= 1, got {s.lift_upsample}")
        self.lift_upsample = s.lift_upsample
        c, cv = s.context_channels, self.view.out_channels
        self.temporal = conv3d_block(cv * (s.history + 1), cv) if s.history else nn.Identity()
        self.encoder = conv3d_block(cv, c)
        self.decoder = build_decoder(s.decoder, c, s.decoder_channels, s.decoder_blocks, s.num_classes, self.grid.shape[2])
        self.feature_channels = c

    def features(self, images: Tensor, with_c2: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """images (B, N, 3, H, W) -> the lift's features (B, N, C, h, w): backbone, neck, ``lift_upsample``;
        ``with_c2``: also the backbone's stride-4 C2 (B, N, C2, H / 4, W / 4)."""
        b, n = images.shape[:2]
        levels = self.backbone(images.flatten(0, 1), with_c2=with_c2)
        f = self.neck(*levels[1:]) if with_c2 else self.neck(*levels)
        f = upsample_for_lift(f, self.lift_upsample)
        f = f.view(b, n, *f.shape[1:])
        return (f, levels[0].contiguous().view(b, n, *levels[0].shape[1:])) if with_c2 else f

    def encode(self, images: Tensor, K, cam2ego, img_aug, bda, depth_bins: Tensor | None = None,
               prev_images: Tensor | None = None, cur_from_prev: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """One frame's volume and depth; ``prev_images`` (B, N, 3, H, W) and ``cur_from_prev`` (B, 4, 4): the
        previous keyframe a stereo lift matches against (its backbone runs without gradients)."""
        if prev_images is None:
            return self.view(self.features(images), K, cam2ego, img_aug, bda, tuple(images.shape[-2:]), depth_bins)
        with torch.no_grad():
            prev = self.features(prev_images, self.stereo_c2)
        cur = self.features(images, self.stereo_c2)
        f, pair = (cur[0], (cur[1], prev[1])) if self.stereo_c2 else (cur, (cur, prev))
        return self.view(f, K, cam2ego, img_aug, bda, tuple(images.shape[-2:]), depth_bins, pair, cur_from_prev)

    def lift_shape(self, image_hw: tuple[int, int]) -> tuple[int, int]:
        """(h, w) of the feature map the lift casts its rays from, for (H, W) input images."""
        return lift_feature_shape(tuple(image_hw), self.lift_upsample, self.feature_stride)

    def forward(self, images: Tensor, K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor,
                history_images: Tensor | None = None, history_poses: Tensor | None = None,
                depth_bins: Tensor | None = None) -> dict[str, Tensor]:
        """images (B, N, 3, H, W); K (B, N, 3, 3); cam2ego (B, N, 4, 4); img_aug (B, N, 3, 3);
        bda (B, 4, 4); history_images (B, k, N, 3, H, W); history_poses (B, k, 4, 4) history -> current;
        depth_bins (B, N, h, w) int64, the LiDAR depth bins of ``[student] depth_oracle`` (required
        there, refused otherwise; the history frames keep their predicted depth)."""
        if self.depth_oracle != (depth_bins is not None):
            raise ValueError("[student] depth_oracle students take depth_bins (the LiDAR's, "
                             "radocc.engine.module.depth_targets) and other students none")
        frames = self.cfg.student.history_frames
        if frames:
            if history_images is None or history_poses is None:
                raise ValueError(f"this student takes {frames} history frame(s): pass history_images and history_poses")
            if history_images.shape[1] != frames:
                raise ValueError(f"history_images has {history_images.shape[1]} frames, the config asks {frames}")
        prev, pose = (history_images[:, 0], history_poses[:, 0]) if self.stereo else (None, None)
        vol, depth = self.encode(images, K, cam2ego, img_aug, bda, depth_bins, prev, pose)
        if self.history:
            vols = [vol]
            for j in range(self.history):
                hv, _ = self.encode(history_images[:, j], K, cam2ego, img_aug, bda)
                vols.append(warp_volume(hv, history_poses[:, j], self.grid))
            vol = self.temporal(torch.cat(vols, 1))
        feats = self.encoder(vol)
        return {"logits": self.decoder(feats), "features": feats, "depth": depth}
