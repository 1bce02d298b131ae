"""TPVFormer-style camera student (the paper's sparse track, Table 2; Huang et al., CVPR 2023).

Three tri-perspective-view planes of learnable queries — top ``xy`` (X' x Y'), side ``yz`` (Y' x Z)
and front ``zx`` (Z x X'), X' = X / downsample, Y' = Y / downsample — attend to the multi-view image
features by deformable attention at reference points lifted along each query's missing axis and
projected into every camera (K, cam2ego, img_aug, bda), and to each other by cross-view hybrid
attention. A 3D point's feature is the sum of its bilinear samples from the three planes; an MLP
(Linear, Softplus, Linear) and a linear classifier give its C + 1 logits. The dense output is the
same decoder at every voxel centre, so the renderer and the Occ3D metric see it like any student.

Plane maps are (B, C, A, B') with A the first axis of the plane's name, so a point with normalised
grid coordinates (nx, ny, nz) in [0, 1] reads xy at (W = ny, H = nx), yz at (nz, ny), zx at (nx, nz).
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from radocc.models.config import ModelConfig
from radocc.models.layers import FPNNeck, ImageBackbone, _prior_bias
from radocc.ops.deform_attn import MultiScaleDeformableAttention
from radocc.ops.depth import project_points

__all__ = ["TPVStudent"]


def _centres(n: int, device=None, dtype=torch.float32) -> Tensor:
    """Normalised cell centres (i + 0.5) / n, i = 0..n-1."""
    return (torch.arange(n, device=device, dtype=dtype) + 0.5) / n


class TPVLayer(nn.Module):
    """One TPVFormer encoder layer: cross-view hybrid attention, norm, image cross-attention, norm,
    FFN, norm (post-norm, as TPVFormer's operation order)."""

    def __init__(self, channels: int, heads: int, points: int, hybrid_points: int, ffn: int) -> None:
        super().__init__()
        self.hybrid = MultiScaleDeformableAttention(channels, heads, 3, hybrid_points) if hybrid_points else None
        self.cross = MultiScaleDeformableAttention(channels, heads, 1, points)
        self.norms = nn.ModuleList([nn.LayerNorm(channels) for _ in range(3)])
        self.ffn = nn.Sequential(nn.Linear(channels, ffn), nn.ReLU(inplace=True), nn.Linear(ffn, channels))


class TPVStudent(nn.Module):
    """Camera-only TPV occupancy model. ``forward`` takes images and camera geometry (no LiDAR) and,
    optionally, query points.

    Returns a dict: ``logits`` (B, C+1, X, Y, Z) at the voxel centres, ``features`` (B, F, X, Y, Z)
    (the summed plane features, before the decoder MLP), ``depth`` None (no depth distribution), and
    with ``points`` (a list of (P_b, 3) in the BEV-augmented ego frame) ``point_logits`` (a list of
    (P_b, C+1)) and ``point_inside`` (a list of (P_b,) bool: inside the grid; outside points are
    decoded at the nearest border cell, callers drop them).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        s, t = cfg.student, cfg.tpv
        if s.depth_oracle:
            raise ValueError("[student] depth_oracle replaces the LSS lift's depth; the TPV student has none")
        if s.stereo:
            raise ValueError("[student] stereo matches the LSS lift's depth bins; the TPV student has none")
        if s.camera_aware:
            raise ValueError("[student] camera_aware gates the LSS lift's depth branch; the TPV student has none")
        self.cfg, self.grid = cfg, cfg.grid.build()
        X, Y, Z = self.grid.shape
        if X % t.downsample or Y % t.downsample:
            raise ValueError(f"[tpv] downsample {t.downsample} must divide the grid's X and Y ({X} x {Y})")
        if t.points % t.pillar_points:
            raise ValueError(f"[tpv] points ({t.points}) must be a multiple of pillar_points ({t.pillar_points})")
        self.image_size = tuple(s.image_size)
        self.backbone = ImageBackbone.for_student(s)
        self.neck = FPNNeck(self.backbone.out_channels, s.neck_channels, s.channels_last)
        c = t.channels
        self.input_proj = nn.Conv2d(s.neck_channels, c, 1)
        self.plane_shapes = {"xy": (X // t.downsample, Y // t.downsample), "yz": (Y // t.downsample, Z),
                             "zx": (Z, X // t.downsample)}
        self.queries = nn.ParameterDict({k: nn.Parameter(torch.randn(a * b, c) * 0.02) for k, (a, b) in self.plane_shapes.items()})
        self.layers = nn.ModuleList([TPVLayer(c, t.heads, t.points, t.hybrid_points, t.ffn_channels) for _ in range(t.layers)])
        self.decoder = nn.Sequential(nn.Linear(c, t.hidden_channels), nn.Softplus(), nn.Linear(t.hidden_channels, c))
        self.classifier = nn.Linear(c, s.num_classes)
        _prior_bias(self.classifier, s.num_classes, 1)
        self.pillar_points, self.hybrid_points = t.pillar_points, t.hybrid_points
        self.feature_channels = c
        self.history = 0
        self.rebatch = True
        """Cross-attention from each camera's visible queries only (False: every query, masked; the
        same result, kept as the reference the fast path is tested against)."""

    # -- geometry ---------------------------------------------------------------------------------
    def plane_points(self, device=None, dtype=torch.float32, r: int | None = None) -> dict[str, Tensor]:
        """Per plane, the normalised grid coordinates (Q, R, 3) of each query's reference points: its
        cell centre on the plane, ``r`` (default ``pillar_points``) cell centres along the missing axis."""
        r = r or self.pillar_points
        out = {}
        for name, (a, b) in self.plane_shapes.items():
            ca, cb, cr = _centres(a, device, dtype), _centres(b, device, dtype), _centres(r, device, dtype)
            A, B, R = torch.meshgrid(ca, cb, cr, indexing="ij")  # (a, b, r)
            if name == "xy":
                xyz = torch.stack([A, B, R], -1)
            elif name == "yz":
                xyz = torch.stack([R, A, B], -1)
            else:  # zx
                xyz = torch.stack([B, R, A], -1)
            out[name] = xyz.reshape(a * b, r, 3)
        return out

    def _to_metres(self, n: Tensor) -> Tensor:
        lo = torch.tensor(self.grid.lower, dtype=n.dtype, device=n.device)
        hi = torch.tensor(self.grid.upper, dtype=n.dtype, device=n.device)
        return lo + n * (hi - lo)

    def reference_pixels(self, K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor) -> tuple[Tensor, Tensor]:
        """Every plane query's reference points projected into every camera.

        Returns ``ref`` (B, N, Q, R, 2): normalised augmented-image coordinates (x / W, y / H), -2
        where the point is behind the camera or outside the image, and ``hit`` (B, N, Q) bool: the
        query has a reference point in that camera's image. Q runs over xy, yz, zx in that order.
        """
        H, W = self.image_size
        pts = torch.cat([self._to_metres(p) for p in self.plane_points(K.device, K.dtype).values()])  # (Q, R, 3)
        q, r, _ = pts.shape
        refs, hits = [], []
        for bi in range(K.shape[0]):
            uv, z = project_points(pts.reshape(-1, 3), K[bi], cam2ego[bi], img_aug[bi], bda[bi])  # (N, QR, 2), (N, QR)
            n = uv / torch.tensor([W, H], dtype=uv.dtype, device=uv.device)
            ok = (z > 0.1) & (n >= 0).all(-1) & (n <= 1).all(-1)
            refs.append(torch.where(ok[..., None], n, torch.full_like(n, -2.0)).view(-1, q, r, 2))
            hits.append(ok.view(-1, q, r).any(-1))
        return torch.stack(refs), torch.stack(hits)

    _PAIRS = {"xy": (1, 0), "yz": (2, 1), "zx": (0, 2)}
    """Per plane, the grid axes of its maps' W and H coordinates."""

    def _hybrid_refs(self, b: int, device, dtype) -> Tensor:
        """Reference points of every query in the three planes (B, Q, 3, R, 2), R = hybrid_points: the
        query's cell with R anchors along its missing axis, read in each plane at (W, H) = the plane's
        two axes; in its own plane the R points coincide at its cell (the offsets fan them out)."""
        pts = torch.cat(list(self.plane_points(device, dtype, self.hybrid_points).values()))  # (Q, R, 3)
        lv = [torch.stack([pts[..., w], pts[..., h]], -1) for w, h in self._PAIRS.values()]
        return torch.stack(lv, 1)[None].expand(b, -1, -1, -1, -1)

    # -- network ----------------------------------------------------------------------------------
    def image_features(self, images: Tensor) -> Tensor:
        """(B, N, 3, H, W) -> (B, N, C, h, w) at the neck's stride."""
        b, n = images.shape[:2]
        f = self.input_proj(self.neck(*self.backbone(images.flatten(0, 1))))
        return f.view(b, n, *f.shape[1:])

    def planes(self, images: Tensor, K: Tensor | None, cam2ego: Tensor | None, img_aug: Tensor | None, bda: Tensor | None,
               refs: tuple[Tensor, Tensor] | None = None) -> dict[str, Tensor]:
        """The three plane maps after the encoder: {"xy": (B, C, X', Y'), "yz": (B, C, Y', Z), "zx": (B, C, Z, X')}.
        ``refs``: ``reference_pixels``' output computed beforehand (a fixed rig: export); then the
        camera arguments are not used, and the masked path runs (static shapes for torch.export)."""
        feats = self.image_features(images)
        b, n, c, h, w = feats.shape
        q = torch.cat([self.queries[k] for k in ("xy", "yz", "zx")])[None].expand(b, -1, -1)  # (B, Q, C)
        ref, hit = refs if refs is not None else self.reference_pixels(K, cam2ego, img_aug, bda)
        nq = q.shape[1]
        value = feats.flatten(3).transpose(2, 3).reshape(b * n, h * w, c)
        ref_bn = ref.reshape(b * n, nq, ref.shape[3], 2)
        count = hit.sum(1).clamp(min=1).to(q.dtype)  # (B, Q): cameras that see the query
        sizes = [a * bb for a, bb in self.plane_shapes.values()]
        shapes = list(self.plane_shapes.values())
        href = self._hybrid_refs(b, q.device, q.dtype) if self.hybrid_points else None
        # each camera attends only from the queries it sees (TPVFormer's re-batching): their indices,
        # padded to the largest count with a masked dummy
        hit_bn = hit.reshape(b * n, nq)
        vis = hit_bn.sum(1)
        rebatch = self.rebatch and refs is None
        top = int(vis.max()) if rebatch else nq
        if rebatch:
            order = torch.argsort((~hit_bn).to(torch.int8), dim=1, stable=True)[:, :top]  # visible first
            keep = torch.arange(top, device=q.device)[None] < vis[:, None]  # (BN, top)
            ref_sel = torch.gather(ref_bn, 1, order[..., None, None].expand(-1, -1, *ref_bn.shape[2:]))
        else:
            order = torch.arange(nq, device=q.device)[None].expand(b * n, -1)
            keep, ref_sel = hit_bn, ref_bn
        batch_of = torch.arange(b, device=q.device).repeat_interleave(n)  # (BN,)
        for layer in self.layers:
            if layer.hybrid is not None:
                maps = q  # the planes' current features as 3 levels, row-major: the queries' own order
                q = layer.norms[0](q + layer.hybrid(q, maps, shapes, href))
            qc = q[batch_of[:, None], order]  # (BN, top, C)
            cross = layer.cross(qc, value, [(h, w)], ref_sel, key_mask=keep)  # (BN, top, C), 0 where padded
            acc = q.new_zeros(b, nq, c).index_put_((batch_of[:, None].expand_as(order), order), cross.to(q.dtype), accumulate=True)
            q = layer.norms[1](q + acc / count[..., None])
            q = layer.norms[2](q + layer.ffn(q))
        out = {}
        for (name, (a, bb)), part in zip(self.plane_shapes.items(), q.split(sizes, dim=1)):
            out[name] = part.transpose(1, 2).reshape(b, c, a, bb)
        return out

    def _head(self) -> tuple[Tensor, Tensor]:
        """The decoder's second Linear and the classifier are linear in a row: one (C+1, hidden) map."""
        _, _, second = self.decoder
        return self.classifier.weight @ second.weight, self.classifier.weight @ second.bias + self.classifier.bias

    def decode(self, fused: Tensor) -> Tensor:
        """(..., C) summed plane features -> (..., C+1) logits: Linear, Softplus, Linear, classifier (the
        last two as one product, ``_head``)."""
        w, b = self._head()
        return F.linear(F.softplus(self.decoder[0](fused)), w, b)

    def dense_logits(self, planes: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``decode`` at every voxel centre: logits (B, C+1, X, Y, Z) and the summed features
        (B, C, X, Y, Z) they decode. (Moving the first Linear before the upsampling, which is exact
        too, was measured slower here: the broadcast sum then runs at the hidden width.)"""
        fused = self.dense(planes)
        return self.decode(fused.permute(0, 2, 3, 4, 1)).permute(0, 4, 1, 2, 3).contiguous(), fused

    def dense(self, planes: dict[str, Tensor]) -> Tensor:
        """Summed plane features at every voxel centre (B, C, X, Y, Z): each plane upsampled bilinearly
        to the grid (align_corners=False, borders clamped) and broadcast along its missing axis."""
        X, Y, Z = self.grid.shape
        xy = F.interpolate(planes["xy"], size=(X, Y), mode="bilinear", align_corners=False)
        yz = F.interpolate(planes["yz"], size=(Y, Z), mode="bilinear", align_corners=False)
        zx = F.interpolate(planes["zx"], size=(Z, X), mode="bilinear", align_corners=False)
        return xy[..., None] + yz[:, :, None] + zx.permute(0, 1, 3, 2)[:, :, :, None]

    def sample_points(self, planes: dict[str, Tensor], points: Tensor, bi: int) -> tuple[Tensor, Tensor]:
        """Summed plane features (P, C) at ``points`` (P, 3, metres, grid frame) of batch element
        ``bi``, and whether each point is inside the grid."""
        lo = torch.tensor(self.grid.lower, dtype=points.dtype, device=points.device)
        hi = torch.tensor(self.grid.upper, dtype=points.dtype, device=points.device)
        n = (points - lo) / (hi - lo)
        inside = ((n >= 0) & (n < 1)).all(-1)
        g = 2 * n - 1
        f = 0
        for name, (wa, ha) in self._PAIRS.items():
            grid = torch.stack([g[:, wa], g[:, ha]], -1).view(1, 1, -1, 2).to(planes[name].dtype)
            f = f + F.grid_sample(planes[name][bi:bi + 1], grid, mode="bilinear", padding_mode="border",
                                  align_corners=False)[0, :, 0].T
        return f, inside

    def forward(self, images: Tensor, K: Tensor, cam2ego: Tensor, img_aug: Tensor, bda: Tensor,
                history_images: Tensor | None = None, history_poses: Tensor | None = None,
                points: list[Tensor] | None = None) -> dict:
        if history_images is not None:
            raise ValueError("the TPV student takes no history frames (TPVFormer is single-frame)")
        planes = self.planes(images, K, cam2ego, img_aug, bda)
        logits, fused = self.dense_logits(planes)
        out = {"logits": logits, "features": fused, "depth": None}
        if points is not None:
            pl, pin = [], []
            for bi, p in enumerate(points):
                f, inside = self.sample_points(planes, p[:, :3], bi)
                pl.append(self.decode(f))
                pin.append(inside)
            out["point_logits"], out["point_inside"] = pl, pin
        return out
