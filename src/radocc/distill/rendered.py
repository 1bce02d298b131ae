"""One module a training step calls: sample rays once, render teacher and student, return losses."""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from radocc.distill.baselines import silog_loss
from radocc.distill.rdc import KL_REDUCTIONS, check_rdc_variant, rdc_loss
from radocc.distill.rsc import sad_loss, semantic_kl_loss
from radocc.ops import (
    RenderOutput,
    VoxelGrid,
    density_from_logits,
    make_samples,
    ray_depth_scale,
    rays_from_pixels,
    render_samples,
    sample_pixels,
    semantics_from_logits,
)
from radocc.ops.density import DENSITY_MODES
from radocc.ops.rays import Rays
from radocc.ops.samplers import SAMPLERS, authors_num_samples

__all__ = ["RenderedDistillation", "DistillRenders", "ray_class_weights"]


def ray_class_weights(semantics_teacher: Tensor, escaped_teacher: Tensor, power: float = 1.0) -> Tensor:
    """Per-ray weights that balance the rays by the class the teacher renders on them.

    Each ray is put in a group: the argmax of the teacher's rendered semantics, or one more group
    for rays whose escaped mass is above 0.5 (the teacher sees nothing there; a ray that misses the
    grid, with no samples, has escaped mass 1 and counts in that group too). A ray in a group of
    n_g rays gets n_g ** -power, and the weights are scaled to mean 1 over the rays: ``power=0`` is
    the plain mean (every weight 1), ``power=1`` gives every group present the same total weight.
    Not in the paper (an option outside it, off by default): with the plain mean the many rays
    ending on the ground and the free space in front of it outweigh the few that end on objects.

    Args:
        semantics_teacher: (R, C) the teacher's rendered semantics (logits or probabilities).
        escaped_teacher: (R,) the teacher's escaped mass T_{N+1} on the same rays.
        power: >= 0.
    Returns:
        (R,) float32 weights, mean 1 (empty if R = 0), no gradient.
    """
    if not (power >= 0 and math.isfinite(power)):
        raise ValueError(f"power must be a finite number >= 0, got {power}")
    r, c = semantics_teacher.shape
    if escaped_teacher.shape != (r,):
        raise ValueError(f"escaped_teacher must be (R,) = ({r},), got {tuple(escaped_teacher.shape)}")
    if r == 0:
        return semantics_teacher.new_zeros(0, dtype=torch.float32)
    with torch.no_grad():
        group = semantics_teacher.float().argmax(-1)
        group = torch.where(escaped_teacher > 0.5, torch.full_like(group, c), group)
        counts = torch.bincount(group, minlength=c + 1).float()
        w = counts[group].pow(-float(power))
        return w * (r / w.sum())


@dataclass
class DistillRenders:
    """What the last call rendered (for figures): the rays, both renders, the rays' segment ids."""

    rays: Rays
    teacher: RenderOutput
    student: RenderOutput
    segment_ids: Tensor | None


class RenderedDistillation(nn.Module):
    """Rendering-assisted distillation (RDC + RSC) between a frozen teacher and a student.

    Call it with both models' occupancy logits (B, C+1, X, Y, Z) and the batch's cameras. It draws
    ``num_rays`` pixels across all views of the batch (among those ``pixel_mask`` allows), renders
    both volumes on the same samples (the teacher under ``no_grad``), and returns a dict of named,
    weighted losses. The paper's recipe is the default; the authors' code is ``sampler="fixed"``,
    ``rdc_variant="authors"``, ``rdc_temperature=10``, ``kl_reduction="bin"``,
    ``density_mode="softplus"``, ``num_rays=0`` with a LiDAR ``pixel_mask`` (``configs/recipes/``).

    Args:
        grid: the voxel grid of the logits.
        num_rays: rays drawn per call across the whole batch (paper: 80,000); 0 = every pixel the
            mask allows (the authors: every pixel with a LiDAR return).
        sampler, step_size, early_stop_eps: renderer settings (see :func:`radocc.ops.render_volume`);
            ``"fixed"`` is the authors' sampler (N samples per ray at z-depth steps of
            ``fixed_stepsize`` voxels, see :func:`radocc.ops.sample_fixed`).
        fixed_stepsize: the ``"fixed"`` sampler's step in voxel units (the authors' depth-bin step, 0.5).
        fixed_drop_outside: the ``"fixed"`` sampler's samples outside the box (weight 0 in both
            renders) are left out of the rendering and counted back into the RDC in closed form
            (``rdc_loss(num_bins=N)``): the same losses and gradients at 43% of the samples on the
            demo's LiDAR-pixel rays. False renders all N samples of every ray (the reference path).
        density_mode: how logits become density (``"prob"`` or ``"softplus"``).
        lambda_rdc, lambda_sad, lambda_kl: loss weights (paper supp. Table 2 best: 100, 10, 10);
            a weight of 0 switches that loss off.
        lambda_silog: weight of RDC(-), SILog on rendered depth (off by default).
        rdc_variant, rdc_temperature: see :func:`radocc.distill.rdc_loss`.
        kl_reduction: ``"ray"`` (each KL averaged over rays, DESIGN.md) or ``"bin"`` (also divided by
            the number of bins: N + 1 for RDC, C for the semantic KL; the authors' code's convention,
            under which the paper's weights were chosen). See :func:`radocc.distill.rdc_loss`.
        ray_balance: ``power`` of :func:`ray_class_weights` for the RDC and semantic-KL means over
            rays (0 = the plain mean of the paper and DESIGN.md; 1 = every class the teacher renders
            weighs the same); SAD is unchanged.
        lambda_render_depth, lambda_render_sem: the student's own rendering supervision (RenderOcc,
            the authors' ``use_nerf_loss``): SILog of its rendered z-depth against the LiDAR z-depth,
            and CE of its rendered semantics against the LiDAR class, on the rays whose pixel has a
            return (``lidar_depth`` / ``lidar_class`` maps). Off by default; no teacher is needed for them.
        free_index: channel of the free class.
    """

    def __init__(
        self,
        grid: VoxelGrid,
        num_rays: int = 80_000,
        sampler: str = "voxel",
        step_size: float = 0.2,
        density_mode: str = "prob",
        lambda_rdc: float = 100.0,
        lambda_sad: float = 10.0,
        lambda_kl: float = 10.0,
        lambda_silog: float = 0.0,
        rdc_variant: str = "kl",
        rdc_temperature: float = 1.0,
        kl_reduction: str = "ray",
        early_stop_eps: float = 1e-4,
        free_index: int = -1,
        keep_renders: bool = False,
        ray_balance: float = 0.0,
        fixed_stepsize: float = 0.5,
        lambda_render_depth: float = 0.0,
        lambda_render_sem: float = 0.0,
        fixed_drop_outside: bool = True,
    ) -> None:
        super().__init__()
        if density_mode not in DENSITY_MODES:
            raise ValueError(f"density_mode must be one of {DENSITY_MODES}, got {density_mode!r}")
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        rdc_variant = check_rdc_variant(rdc_variant, rdc_temperature)
        if kl_reduction not in KL_REDUCTIONS:
            raise ValueError(f"kl_reduction must be one of {KL_REDUCTIONS}, got {kl_reduction!r}")
        if num_rays < 0:
            raise ValueError(f"num_rays must be >= 0 (0 = every allowed pixel), got {num_rays}")
        for name, value in (("lambda_rdc", lambda_rdc), ("lambda_sad", lambda_sad), ("lambda_kl", lambda_kl),
                            ("lambda_silog", lambda_silog), ("ray_balance", ray_balance),
                            ("lambda_render_depth", lambda_render_depth), ("lambda_render_sem", lambda_render_sem)):
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number >= 0, got {value}")
        self.grid, self.num_rays, self.sampler, self.step_size = grid, num_rays, sampler, step_size
        self.density_mode, self.free_index, self.early_stop_eps = density_mode, free_index, early_stop_eps
        self.lambda_rdc, self.lambda_sad, self.lambda_kl, self.lambda_silog = lambda_rdc, lambda_sad, lambda_kl, lambda_silog
        self.rdc_variant, self.rdc_temperature, self.kl_reduction = rdc_variant, rdc_temperature, kl_reduction
        self.keep_renders, self.ray_balance, self.fixed_stepsize = keep_renders, ray_balance, fixed_stepsize
        self.lambda_render_depth, self.lambda_render_sem = lambda_render_depth, lambda_render_sem
        self.fixed_drop_outside = fixed_drop_outside
        self.last: DistillRenders | None = None

    @property
    def needs_teacher(self) -> bool:
        """Whether any loss compares with the teacher (the render supervision alone does not)."""
        return self.lambda_rdc > 0 or self.lambda_sad > 0 or self.lambda_kl > 0 or self.lambda_silog > 0

    def _render(self, logits: Tensor, samples, need_sem: bool) -> RenderOutput:
        density = density_from_logits(logits, self.density_mode, self.free_index, self.grid.voxel_size[0])
        semantics = semantics_from_logits(logits, self.free_index) if need_sem else None
        return render_samples(density, semantics, samples, self.early_stop_eps)

    def forward(
        self,
        teacher_logits: Tensor | None,
        student_logits: Tensor,
        K: Tensor,
        cam2ego: Tensor,
        image_size: tuple[int, int],
        img_aug: Tensor | None = None,
        bda: Tensor | None = None,
        segments: Tensor | None = None,
        pixel_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
        lidar_depth: Tensor | None = None,
        lidar_class: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Weighted distillation losses.

        Args:
            teacher_logits, student_logits: (B, C+1, X, Y, Z) on ``grid`` (the teacher's may be None
                when only the render supervision is on).
            K: (B, N, 3, 3); cam2ego: (B, N, 4, 4); image_size: (H, W) of the (augmented) images.
            img_aug: (B, N, 3, 3) or None; bda: (B, 4, 4) or None.
            segments: (B, N, H, W) int segment map per view (-1 = none), needed by SAD.
            pixel_mask: (B, N, H, W) bool, pixels rays may be drawn from.
            generator: for the ray draw.
            lidar_depth: (B, N, H, W) z-depth of the LiDAR return in each pixel (0 = none), needed by
                ``lambda_render_depth``; lidar_class: (B, N, H, W) int64 its lidarseg class 1..16
                (0 = none or 'others'), needed by ``lambda_render_sem``.
        Returns:
            dict with ``loss_rdc``, ``loss_sad``, ``loss_kl``, ``loss_silog``, ``loss_render_depth``,
            ``loss_render_sem`` for each loss whose weight is > 0, already multiplied by its weight.
        """
        if self.needs_teacher and teacher_logits is None:
            raise ValueError("the distillation losses need the teacher's logits")
        if teacher_logits is not None and teacher_logits.shape != student_logits.shape:
            raise ValueError(
                f"teacher and student logits must match, got {tuple(teacher_logits.shape)} and "
                f"{tuple(student_logits.shape)}"
            )
        if student_logits.dim() != 5 or tuple(student_logits.shape[2:]) != self.grid.shape:
            raise ValueError(f"logits must be (B, C+1, {', '.join(map(str, self.grid.shape))}), got {tuple(student_logits.shape)}")
        b, n = K.shape[:2]
        h, w = image_size
        for name, m in (("segments", segments), ("lidar_depth", lidar_depth), ("lidar_class", lidar_class)):
            if m is not None and tuple(m.shape) != (b, n, h, w):
                raise ValueError(f"{name} must be (B, N, H, W) = {(b, n, h, w)}, got {tuple(m.shape)}")
        if self.lambda_sad > 0 and segments is None:
            raise ValueError("SAD needs segments (B, N, H, W); pass segments= or set lambda_sad=0")
        if self.lambda_render_depth > 0 and lidar_depth is None:
            raise ValueError("the render depth supervision needs lidar_depth (B, N, H, W)")
        if self.lambda_render_sem > 0 and lidar_class is None:
            raise ValueError("the render semantic supervision needs lidar_class (B, N, H, W)")
        num = self.num_rays if self.num_rays > 0 else b * n * h * w
        bi, vi, pix = sample_pixels(num, b, n, h, w, mask=pixel_mask, generator=generator, device=K.device)
        rays = rays_from_pixels(bi, vi, pix, K, cam2ego, img_aug, bda)
        zscale = ray_depth_scale(rays, cam2ego, bda)
        drop = self.sampler == "fixed" and self.fixed_drop_outside
        samples = make_samples(rays, self.grid, self.sampler, self.step_size, depth_scale=zscale,
                               fixed_stepsize=self.fixed_stepsize, keep_outside=not drop)
        num_bins = authors_num_samples(self.grid, self.fixed_stepsize) if drop else None
        need_sem = self.lambda_sad > 0 or self.lambda_kl > 0
        balance = self.ray_balance > 0 and (self.lambda_rdc > 0 or self.lambda_kl > 0)
        teacher, ray_w = None, None
        if self.needs_teacher:
            with torch.no_grad():
                teacher = self._render(teacher_logits.detach(), samples, need_sem or balance)
                ray_w = ray_class_weights(teacher.semantics, teacher.escaped, self.ray_balance) if balance else None
        student = self._render(student_logits, samples, need_sem or self.lambda_render_sem > 0)
        losses: dict[str, Tensor] = {}
        if self.lambda_rdc > 0:
            losses["loss_rdc"] = self.lambda_rdc * rdc_loss(
                teacher.weights, teacher.escaped, student.weights, student.escaped, samples.ray_indices,
                len(rays), self.rdc_variant, self.rdc_temperature, reduction=self.kl_reduction, ray_weights=ray_w,
                num_bins=num_bins,
            )
        px = pix.long()
        seg_ids = None
        if segments is not None:
            seg_ids = segments[bi, vi, px[:, 1], px[:, 0]].long()
        if self.lambda_sad > 0:
            losses["loss_sad"] = self.lambda_sad * sad_loss(teacher.semantics, student.semantics, seg_ids, bi * n + vi)
        if self.lambda_kl > 0:
            losses["loss_kl"] = self.lambda_kl * semantic_kl_loss(teacher.semantics, student.semantics, self.kl_reduction, ray_w)
        if self.lambda_silog > 0:
            losses["loss_silog"] = self.lambda_silog * silog_loss(teacher.depth, student.depth, teacher.escaped < 0.5)
        if self.lambda_render_depth > 0:
            target = lidar_depth[bi, vi, px[:, 1], px[:, 0]].to(student.depth.dtype)
            losses["loss_render_depth"] = self.lambda_render_depth * silog_loss(target, student.depth / zscale, target > 0)
        if self.lambda_render_sem > 0:
            cls = lidar_class[bi, vi, px[:, 1], px[:, 0]].long()
            ok = cls > 0
            ce = (torch.nn.functional.cross_entropy(student.semantics[ok].float(), cls[ok]) if ok.any()
                  else student.semantics.sum() * 0.0)
            losses["loss_render_sem"] = self.lambda_render_sem * ce
        self.last = DistillRenders(rays, teacher, student, seg_ids) if self.keep_renders else None
        return losses
