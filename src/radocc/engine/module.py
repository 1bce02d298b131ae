"""Lightning module for the three training runs: ``teacher``, ``baseline`` student, ``distill`` student."""
from __future__ import annotations

import dataclasses

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor

from radocc.classes import FREE
from radocc.distill import RenderedDistillation, feature_kd_loss, prob_kd_loss
from radocc.models import FusionTeacher, ModelConfig, build_student
from radocc.ops.lovasz import lovasz_softmax

STAGES = ("teacher", "baseline", "distill")
PRECISIONS = ("32", "bf16-mixed")
"""The ``[train] precision`` values (Lightning's names)."""
CAMERA_KEYS = ("images", "K", "cam2ego", "img_aug", "bda")


def camera_inputs(batch: dict) -> dict:
    out = {k: batch[k] for k in CAMERA_KEYS}
    if "history_images" in batch:
        out["history_images"], out["history_poses"] = batch["history_images"], batch["history_poses"]
    return out


def student_inputs(model: torch.nn.Module, batch: dict) -> dict:
    """What a student's forward takes from a batch: :func:`camera_inputs`, plus the keyframe LiDAR's
    depth bins at the lift's feature pixels for a ``[student] depth_oracle`` student (a diagnostic)."""
    out = camera_inputs(batch)
    if getattr(model, "depth_oracle", False):
        with torch.no_grad():
            out["depth_bins"] = depth_targets(batch, model.cfg.student, model.lift_shape(tuple(batch["images"].shape[-2:])))
    return out


PER_CAMERA_KEYS = {"images": 1, "K": 1, "cam2ego": 1, "img_aug": 1, "segments": 1, "history_images": 2}
"""The batch's per-camera fields and their camera axis (``history_images`` is (B, T, N, 3, H, W))."""


def draw_cameras(num_cameras: int, k: int, seed: int, step: int) -> Tensor:
    """(k,) sorted indices of the cameras a ``[train] cameras_per_step = k`` step trains on, a function of
    (seed, step) alone, so a resumed run draws the same ones."""
    if not 0 < k <= num_cameras:
        raise ValueError(f"[train] cameras_per_step must be in 1..{num_cameras} (the sample's cameras), got {k}")
    gen = torch.Generator().manual_seed(seed * 1_000_003 + step + 7_777_777)
    return torch.randperm(num_cameras, generator=gen)[:k].sort().values


def camera_subset(batch: dict, cameras: Tensor, grid) -> dict:
    """The batch restricted to ``cameras`` (indices along its camera axis), plus ``view_mask`` (B, X, Y, Z):
    the voxels of ``grid`` those cameras see (:func:`radocc.ops.visibility.voxels_in_view`), which the
    student's losses intersect with their mask. Fields that are not per camera pass unchanged."""
    from radocc.ops.visibility import voxels_in_view

    out = dict(batch)
    for key, axis in PER_CAMERA_KEYS.items():
        if key in out:
            out[key] = out[key].index_select(axis, cameras.to(out[key].device))
    out["view_mask"] = voxels_in_view(grid, out["K"], out["cam2ego"], out["img_aug"], out["bda"],
                                      tuple(out["images"].shape[-2:]))
    return out


def coarse_batch(batch: dict, size: tuple[int, int]) -> dict:
    """The batch with its camera images (and history images) resized to ``size`` and ``img_aug`` rescaled with
    them (:func:`radocc.ops.rays.resize_images`). Every geometric target (LiDAR depth bins, rays) is computed
    from these, so they follow too. Segment maps stay at full size: the rendered losses map them onto their
    render grid by the pixel-centre rule (:func:`segments_on_grid`), so each ray takes the segment at its
    pixel's centre in the full image, one resampling instead of two."""
    from radocc.ops.rays import resize_images

    size = tuple(int(v) for v in size)
    out = dict(batch)
    out["images"], out["img_aug"] = resize_images(batch["images"], batch["img_aug"], size)
    if "history_images" in batch:
        out["history_images"], _ = resize_images(batch["history_images"], None, size)
    return out


def float32_outputs(out: dict) -> dict:
    """A model's outputs with every floating tensor (and list of them) as float32: what a forward under
    bfloat16 autocast returns, made ready for losses computed in float32; float32 tensors pass as they are."""

    def f32(v):
        if isinstance(v, Tensor) and v.is_floating_point():
            return v.float()
        if isinstance(v, (list, tuple)):
            return type(v)(f32(x) for x in v)
        return v

    return {k: f32(v) for k, v in out.items()}


def check_precision(precision: str) -> None:
    """Refuses a ``[train] precision`` that is not one of :data:`PRECISIONS`."""
    if precision not in PRECISIONS:
        raise ValueError(f"[train] precision must be one of {PRECISIONS}, got {precision!r}")


def select_mask(batch: dict, which: str) -> Tensor | None:
    if which == "camera":
        return batch["mask_camera"]
    if which == "lidar":
        return batch["mask_lidar"]
    if which == "none":
        return None
    raise ValueError(f"mask must be 'camera', 'lidar' or 'none', got {which!r}")


def occupancy_loss(logits: Tensor, labels: Tensor, mask: Tensor | None, weight: Tensor | None = None) -> Tensor:
    """BEVDet's occupancy loss: cross-entropy over the voxels inside ``mask``."""
    ce = F.cross_entropy(logits, labels, weight=weight, reduction="none")
    if mask is None:
        return ce.mean()
    m = mask.to(ce.dtype)
    return (ce * m).sum() / m.sum().clamp(min=1.0)


def voxel_lovasz(logits: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Lovasz-softmax over the voxels of a dense prediction (OccFormer / SurroundOcc add it to the
    voxel CE): every class including free, averaged over the classes present, on the voxels in ``mask``.

    logits (B, C, X, Y, Z); target (B, X, Y, Z) int64 class; mask (B, X, Y, Z) bool or None (all).
    """
    probs = logits.float().softmax(1).movedim(1, -1)  # (B, X, Y, Z, C), float32 for the sort
    if mask is None:
        mask = torch.ones_like(target, dtype=torch.bool)
    m = mask.bool()
    return lovasz_softmax(probs[m], target[m])


def depth_loss(depth_probs: Tensor, bins: Tensor) -> Tensor:
    """BEVDet's depth loss: binary cross-entropy between depth distributions and one-hot LiDAR bins,
    summed over bins and over the pixels that have a point, divided by their number.

    Args:
        depth_probs: (B, N, D, h, w) softmax over depth bins.
        bins: (B, N, h, w) int64 target bin, -1 where no point (see :func:`radocc.ops.depth.depth_bin_index`).
    Returns:
        scalar; 0 (with a gradient path) when no pixel has a point.
    """
    d = depth_probs.shape[2]
    probs = depth_probs.movedim(2, -1).reshape(-1, d)
    target = bins.reshape(-1)
    fg = target >= 0
    dt = torch.promote_types(probs.dtype, torch.float32)  # half-precision BCE is unsafe
    onehot = F.one_hot(target[fg], d).to(dt)
    with torch.autocast(device_type=probs.device.type, enabled=False):
        bce = F.binary_cross_entropy(probs[fg].to(dt), onehot, reduction="sum")
    return bce / fg.sum().clamp(min=1)


def depth_targets(batch: dict, student_cfg, feat_hw: tuple[int, int]) -> Tensor:
    """(B, N, h, w) target bins (-1 = none) from each sample's keyframe LiDAR points (time lag 0);
    the depth bins are ``student_cfg``'s (a :class:`~radocc.models.config.StudentConfig`)."""
    from radocc.ops.depth import depth_bin_index, depth_map_from_points

    image_hw = tuple(batch["images"].shape[-2:])
    maps = []
    for i, pts in enumerate(batch["points"]):
        pts = pts.to(batch["K"].device)
        if pts.shape[1] > 4:
            pts = pts[pts[:, 4] == 0]
        maps.append(depth_map_from_points(pts[:, :3].to(batch["K"].dtype), batch["K"][i], batch["cam2ego"][i],
                                          batch["img_aug"][i], batch["bda"][i], image_hw, feat_hw))
    s = student_cfg
    return depth_bin_index(torch.stack(maps), s.depth_min, s.depth_max, s.depth_step)


RAY_PIXELS = ("all", "lidar")


def render_grid(batch: dict, scale: float) -> tuple[Tensor, tuple[int, int]]:
    """The batch's render grid (``[train] render_scale``): (B, N, 3, 3) original-image -> grid pixels
    and the grid's (H', W'); ``scale = 1`` is the augmented images' own pixels."""
    from radocc.ops.rays import scale_image_grid

    return scale_image_grid(batch["img_aug"], tuple(batch["images"].shape[-2:]), scale)


def segments_on_grid(segments: Tensor, hw: tuple[int, int]) -> Tensor:
    """(..., H, W) segment maps -> (..., H', W'): each pixel of the render grid takes the segment of the
    image pixel its centre falls in (exact for any ids; the maps unchanged when (H', W') = (H, W))."""
    H, W = segments.shape[-2:]
    if (H, W) == tuple(hw):
        return segments
    rows = ((torch.arange(hw[0], device=segments.device) + 0.5) * (H / hw[0])).long()
    cols = ((torch.arange(hw[1], device=segments.device) + 0.5) * (W / hw[1])).long()
    return segments[..., rows[:, None], cols]


def lidar_pixel_maps(batch: dict, depth_range: tuple[float, float], render_scale: float = 1.0,
                     grid: tuple[Tensor, tuple[int, int]] | None = None) -> tuple[Tensor, Tensor]:
    """Per pixel of every augmented image (or of its render grid), the z-depth and lidarseg class of the
    nearest keyframe LiDAR return (the rays' own ``img_aug`` / ``bda``): the authors' ``render_gt_depth``
    and ``img_semantic``.

    Args:
        batch: a collated batch with ``points`` (keyframe returns: time lag 0) and, when the sample has
            them, ``lidarseg_points`` / ``lidarseg_labels`` (the keyframe sweep, 16 classes, 0 = ignore).
        depth_range: [min, max) z-depth a return must have (the authors: BEVDet's 1-45 m).
        render_scale: the grid per side as a fraction of the images (:func:`render_grid`).
        grid: that grid when the caller has made it (``render_grid(batch, render_scale)``), else made here.
    Returns:
        depth: (B, N, H', W') metres, 0 where no return in range; cls: (B, N, H', W') int64 1..16,
        0 = none; (H', W') the images' size at ``render_scale = 1``.
    Raises:
        ValueError naming the sample when a sample has no LiDAR return in range in any camera.
    """
    from radocc.ops.depth import pixel_maps_from_points

    img_aug, image_hw = render_grid(batch, render_scale) if grid is None else grid
    depths, classes = [], []
    for i in range(batch["images"].shape[0]):
        if "lidarseg_points" in batch:
            pts, lab = batch["lidarseg_points"][i], batch["lidarseg_labels"][i]
        elif "points" in batch:
            pts = batch["points"][i]
            pts = (pts[pts[:, 4] == 0] if pts.shape[1] > 4 else pts)[:, :3]
            lab = torch.zeros(len(pts), dtype=torch.long)
        else:
            pts, lab = torch.zeros(0, 3), torch.zeros(0, dtype=torch.long)
        dev = batch["K"].device
        d, c = pixel_maps_from_points(pts.to(dev, batch["K"].dtype), lab.to(dev), batch["K"][i], batch["cam2ego"][i],
                                      img_aug[i], batch["bda"][i], image_hw)
        ok = (d >= depth_range[0]) & (d < depth_range[1])
        if not ok.any():
            token = batch["token"][i] if "token" in batch else f"#{i}"
            raise ValueError(f"ray_pixels = 'lidar': sample {token} has no LiDAR return at "
                             f"{depth_range[0]:g}-{depth_range[1]:g} m in any camera")
        depths.append(torch.where(ok, d, torch.zeros_like(d)))
        classes.append(torch.where(ok, c, torch.zeros_like(c)))
    return torch.stack(depths), torch.stack(classes)


def voxelise_lidarseg(points: Tensor, labels: Tensor, grid) -> tuple[Tensor, Tensor]:
    """Sparse supervision from one LiDAR sweep: each voxel that holds points takes their majority
    lidarseg class (1..16 = Occ3D 1..16; label 0 = ignore, never counted).

    Args:
        points: (P, 3) ego frame (BEV-augmented like the volume); labels: (P,) int 0..16.
    Returns:
        target: (X, Y, Z) int64 Occ3D labels (FREE where unsupervised); mask: (X, Y, Z) bool, supervised voxels.
    """
    idx, inside = grid.voxel_index(points)
    keep = inside & (labels > 0)
    flat = grid.flat_index(idx[keep])
    votes = torch.bincount(flat * 17 + labels[keep].long(), minlength=grid.num_voxels * 17).view(grid.num_voxels, 17)
    mask = votes.sum(1) > 0
    target = torch.where(mask, votes.argmax(1), torch.full_like(mask, FREE, dtype=torch.long))
    return target.view(grid.shape), mask.view(grid.shape)


def lr_factor(step: int, cfg) -> float:
    """Warm-up from ``warmup_ratio`` over ``warmup_iters``, then step decay or the cyclic policy."""
    if cfg.schedule == "cyclic":
        frac = step / max(1, cfg.max_steps)
        return 1.0 + 9.0 * frac / 0.4 if frac < 0.4 else max(0.0, 10.0 * (1 - (frac - 0.4) / 0.6))
    warm = cfg.warmup_ratio + (1 - cfg.warmup_ratio) * min(1.0, step / max(1, cfg.warmup_iters))
    return warm * (0.1 if step >= cfg.step_at * cfg.max_steps else 1.0)


class OccupancyModule(L.LightningModule):
    """``stage="teacher"`` trains the teacher; ``"baseline"`` the student alone; ``"distill"`` the
    student with the frozen teacher (eval mode, no_grad, not in the optimizer) and the losses the
    config switches on."""

    def __init__(self, cfg: ModelConfig, stage: str, teacher: FusionTeacher | None = None,
                 class_weight: Tensor | None = None) -> None:
        super().__init__()
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {stage!r}")
        self.cfg, self.stage = cfg, stage
        self.save_hyperparameters({"config": dataclasses.asdict(cfg), "stage": stage})
        self.model = FusionTeacher(cfg) if stage == "teacher" else build_student(cfg)
        self.frozen_teacher = None
        self.distill = None
        self.register_buffer("class_weight", class_weight if class_weight is not None else torch.ones(cfg.student.num_classes))
        self.use_class_weight = class_weight is not None
        self.bad_steps = 0
        self._skip_update = False
        t = cfg.train
        if stage != "teacher" and cfg.student.kind == "tpv" and t.lambda_depth > 0:
            raise ValueError("[train] lambda_depth supervises the LSS lift's depth distribution; the TPV student has "
                             "none (set lambda_depth = 0)")
        check_precision(t.precision)
        if t.ray_pixels not in RAY_PIXELS:
            raise ValueError(f"[train] ray_pixels must be one of {RAY_PIXELS}, got {t.ray_pixels!r}")
        if t.cameras_per_step < 0:
            raise ValueError(f"[train] cameras_per_step must be >= 0 (0 = every camera), got {t.cameras_per_step}")
        if t.cameras_per_step and stage != "teacher" and cfg.student.kind == "tpv":
            raise ValueError("[train] cameras_per_step restricts the voxel losses to the cameras drawn; the TPV "
                             "student's point Lovasz is not restricted (set cameras_per_step = 0)")
        if not 0.0 <= t.coarse_until < 1.0:
            raise ValueError(f"[train] coarse_until must be in [0, 1), got {t.coarse_until}")
        if t.coarse_until > 0 and (min(t.coarse_image_size) < 1 or any(int(v) != v for v in t.coarse_image_size)):
            raise ValueError(f"[train] coarse_until > 0 needs a coarse_image_size of two whole numbers (H, W) >= 1, "
                             f"got {t.coarse_image_size}")
        if not 0.0 < t.render_scale <= 1.0:
            raise ValueError(f"[train] render_scale must be in (0, 1], got {t.render_scale}")
        if stage == "distill":
            if teacher is None:
                raise ValueError("stage 'distill' needs a trained teacher (--teacher CKPT)")
            teacher.eval()
            for p in teacher.parameters():
                p.requires_grad_(False)
            self.__dict__["frozen_teacher"] = teacher  # not a submodule: never in the optimizer or the checkpoint
            if t.teacher_source not in ("model", "labels"):
                raise ValueError(f"[train] teacher_source must be 'model' or 'labels', got {t.teacher_source!r}")
            if not 0.0 <= t.distill_start < 1.0:
                raise ValueError(f"[train] distill_start must be in [0, 1), got {t.distill_start}")
            self.distill = rendered_distillation(cfg, t)
        elif stage == "baseline" and (t.lambda_render_depth > 0 or t.lambda_render_sem > 0):
            # the student's own rendering supervision needs no teacher: the baseline has it too
            self.distill = rendered_distillation(cfg, dataclasses.replace(t, lambda_rdc=0.0, lambda_sad=0.0,
                                                                          lambda_kl=0.0, lambda_silog=0.0))

    def forward(self, batch: dict) -> dict:
        if self.stage == "teacher":
            return self.model(batch["points"], **camera_inputs(batch))
        if self.cfg.train.lambda_lovasz > 0 and self.cfg.student.kind == "tpv":  # it decodes the lidarseg points too
            return self.model(**camera_inputs(batch), points=batch["lidarseg_points"])
        return self.model(**student_inputs(self.model, batch))

    def training_step(self, batch: dict, batch_idx: int) -> Tensor:
        # both forwards under the precision plugin's autocast (bfloat16 for "bf16-mixed"), the losses and the
        # rendering in float32
        tout = self._teacher_outputs(batch)  # a frozen teacher sees every camera at full size
        t = self.cfg.train
        if self.stage != "teacher":  # the students' cheaper steps; the teacher stage trains on every full-size camera
            if t.cameras_per_step:
                cams = draw_cameras(batch["images"].shape[1], t.cameras_per_step, t.seed, self.global_step)
                batch = camera_subset(batch, cams, self.cfg.grid.build())
            if self.global_step < int(t.coarse_until * t.max_steps):
                batch = coarse_batch(batch, tuple(t.coarse_image_size))
        out = float32_outputs(self(batch))
        with torch.autocast(self.device.type, enabled=False):
            return self._training_losses(batch, out, tout)

    def _distilling(self) -> bool:
        """Whether this step adds the distillation losses (``distill_start`` leaves the first steps to the baseline)."""
        t = self.cfg.train
        return self.stage == "distill" and self.global_step >= int(t.distill_start * t.max_steps)

    def _teacher_outputs(self, batch: dict) -> dict | None:
        """The frozen teacher's outputs (float32) when this step's losses need them, else None."""
        t = self.cfg.train
        if not self._distilling() or not (t.teacher_source == "model" or t.lambda_prob_kd > 0 or t.lambda_feature_kd > 0):
            return None
        teacher = self.frozen_teacher.to(self.device).eval()
        with torch.no_grad():
            return float32_outputs(teacher(batch["points"], **camera_inputs(batch)))

    def _training_losses(self, batch: dict, out: dict, tout: dict | None) -> Tensor:
        t = self.cfg.train
        weight = self.class_weight if self.use_class_weight else None
        if t.supervision == "sparse":
            grid = self.cfg.grid.build()
            tm = [voxelise_lidarseg(p.to(self.device), l.to(self.device), grid)
                  for p, l in zip(batch["lidarseg_points"], batch["lidarseg_labels"])]
            target, mask = torch.stack([a for a, _ in tm]), torch.stack([m for _, m in tm])
        else:
            target, mask = batch["semantics"], select_mask(batch, t.loss_mask)
        if "view_mask" in batch:  # [train] cameras_per_step: only what the drawn cameras see
            mask = batch["view_mask"] if mask is None else mask & batch["view_mask"]
        losses = {"loss_occ": occupancy_loss(out["logits"], target, mask, weight)}
        if t.lambda_lovasz > 0 and self.stage != "teacher":
            if self.cfg.student.kind == "tpv":  # TPVFormer: at the lidarseg points, the 16 classes
                pl = [lg[inside] for lg, inside in zip(out["point_logits"], out["point_inside"])]
                pt = [lb.to(self.device)[inside] for lb, inside in zip(batch["lidarseg_labels"], out["point_inside"])]
                lov = lovasz_softmax(torch.cat(pl)[:, 1:17].softmax(1), torch.cat(pt) - 1, ignore=-1)
            else:
                lov = voxel_lovasz(out["logits"], target, mask)
            losses["loss_lovasz"] = t.lambda_lovasz * lov
        if t.lambda_depth > 0 and self.stage != "teacher":
            bins = depth_targets(batch, self.cfg.student, tuple(out["depth"].shape[-2:]))
            losses["loss_depth"] = t.lambda_depth * depth_loss(out["depth"], bins)
        if self._distilling():
            if t.teacher_source == "labels":  # the oracle: no teacher forward needed for the rendered losses
                t_logits = oracle_logits(batch["semantics"], out["logits"].shape[1]).to(out["logits"].dtype)
            else:
                t_logits = tout["logits"]
            losses.update(self._render_losses(batch, t_logits, out["logits"]))
            view = batch.get("view_mask")  # [train] cameras_per_step: the KD terms too count what the cameras see
            if t.lambda_prob_kd > 0:
                losses["loss_prob_kd"] = prob_kd_term(t, tout["logits"], out["logits"],
                                                      view if t.prob_kd_axis == "class" else None)
            if t.lambda_feature_kd > 0:
                f_t, f_s = tout["features"], out["features"]
                if f_t.shape[1] != f_s.shape[1]:
                    f_t = f_t[:, : f_s.shape[1]]  # the teacher's fused features are at least as wide
                losses["loss_feature_kd"] = t.lambda_feature_kd * feature_kd_loss(f_t, f_s, view)
        if self.stage == "baseline" and self.distill is not None:
            losses.update(self._render_losses(batch, None, out["logits"]))
        loss = sum(losses.values())
        bad_ranks = self._non_finite_ranks(loss)
        if bad_ranks:
            self.bad_steps += 1
            bad = {k: float(v.detach()) for k, v in losses.items() if not torch.isfinite(v)}
            for logger in self.loggers:  # written now, whatever the logging interval (rank 0's loggers only)
                logger.log_metrics({"train/non_finite_steps": float(self.bad_steps)}, step=self.global_step)
            ddp = self._trainer is not None and self.trainer.world_size > 1
            where, every = (f"rank {self.global_rank}, ", " on every rank") if ddp else ("", "")
            if bad:  # each rank that had one names its terms; all ranks skip the step together
                print(f"{where}step {self.global_step}: non-finite loss {bad}, step skipped{every} "
                      f"({self.bad_steps} of at most {t.max_bad_steps})", flush=True)
            if self.bad_steps >= t.max_bad_steps:
                raise RuntimeError(f"stopping: {self.bad_steps} steps had a non-finite loss (last at step {self.global_step}, "
                                   f"on rank(s) {bad_ranks}: {bad}); lower the learning rate or check the inputs; "
                                   f"the last checkpoint is intact")
            # Lightning refuses a None step under DDP, so every rank backpropagates an exact zero that
            # reaches every parameter (the gradient all-reduce completes), and optimizer_step skips the update.
            self._skip_update = True
            return sum(p.sum() for p in self.model.parameters() if p.requires_grad) * 0.0
        for k, v in losses.items():
            self.log(f"train/{k}", v.detach(), prog_bar=k == "loss_occ", batch_size=b_size(batch))
        self.log("train/loss", loss.detach(), prog_bar=True, batch_size=b_size(batch))
        return loss

    def _render_losses(self, batch: dict, teacher_logits: Tensor | None, student_logits: Tensor) -> dict:
        """This step's rendered losses; the rays are a function of (seed, step)."""
        gen = torch.Generator().manual_seed(self.cfg.train.seed * 1_000_003 + self.global_step)
        return rendered_losses(self.distill, self.cfg, batch, teacher_logits, student_logits, gen)

    def optimizer_step(self, epoch, batch_idx, optimizer, optimizer_closure=None) -> None:
        """Runs the step's closure (training_step, then backward) first, then the update, which a step
        with a non-finite loss on any rank skips on every rank: no weight and no AdamW state changes
        (Lightning's documented way to run the closure without an optimizer step). The update is the
        default one (gradient clipping included), so a finite run computes exactly as before."""
        self._skip_update = False
        optimizer_closure()
        if not self._skip_update:
            optimizer.step()

    def _non_finite_ranks(self, loss: Tensor) -> list[int]:
        """The ranks whose loss is not finite, agreed on by every rank (one all-gather under DDP), so
        that all ranks skip the same step: a rank that skipped alone would leave the others waiting
        in the gradient all-reduce. [] when every loss is finite."""
        flag = (~torch.isfinite(loss.detach())).reshape(1).to(torch.int32)
        if self._trainer is not None and self.trainer.world_size > 1:
            flag = self.all_gather(flag)
        return [r for r, f in enumerate(flag.reshape(-1).tolist()) if f]

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None):
        """Lightning's mixed-precision plugin refuses to clip the gradients of an optimizer that unscales
        them itself (fused AdamW), a GradScaler's concern; bf16 has no scaler (float16, which has one, is
        refused by ``[train] precision``), so there the clip is Lightning's own norm clip over the
        optimizer's parameters, done here."""
        if self.cfg.train.fused_optimizer and gradient_clip_val:
            torch.nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], gradient_clip_val)
            return
        super().configure_gradient_clipping(optimizer, gradient_clip_val, gradient_clip_algorithm)

    def configure_optimizers(self):
        t = self.cfg.train
        opt = torch.optim.AdamW(param_groups(self.model, t.lr, t.backbone_lr_mult), lr=t.lr, weight_decay=t.weight_decay,
                                **({"fused": True} if t.fused_optimizer else {}))
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, t))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def param_groups(model: torch.nn.Module, lr: float, backbone_lr_mult: float = 1.0) -> list[dict]:
    """AdamW parameter groups: the image backbone + neck (``backbone.`` / ``neck.``, a teacher's under
    ``camera.``) at ``lr * backbone_lr_mult``, the rest at ``lr``; frozen parameters left out. One
    group when the factor is 1."""
    if backbone_lr_mult <= 0:
        raise ValueError(f"[train] backbone_lr_mult must be > 0, got {backbone_lr_mult}")
    if backbone_lr_mult == 1.0:  # the parameters' own order: optimizer states of earlier checkpoints still fit
        return [{"params": [p for p in model.parameters() if p.requires_grad]}]
    image, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            parts = name.split(".")
            parts = parts[1:] if parts[0] == "camera" else parts
            (image if parts[0] in ("backbone", "neck") else rest).append(p)
    return [{"params": rest}, {"params": image, "lr": lr * backbone_lr_mult}]


def rendered_distillation(cfg: ModelConfig, t=None) -> RenderedDistillation:
    """The :class:`RenderedDistillation` a config's ``[train]`` table (or ``t``, a ``TrainConfig``) describes;
    the ``fixed`` sampler steps by the student's depth-bin step, as the authors' code does."""
    t = cfg.train if t is None else t
    return RenderedDistillation(cfg.grid.build(), num_rays=t.num_rays, sampler=t.sampler, density_mode=t.density,
                                lambda_rdc=t.lambda_rdc, lambda_sad=t.lambda_sad, lambda_kl=t.lambda_kl,
                                lambda_silog=t.lambda_silog, rdc_variant=t.rdc_variant,
                                rdc_temperature=t.rdc_temperature, kl_reduction=t.kl_reduction,
                                ray_balance=t.ray_balance, fixed_stepsize=cfg.student.depth_step,
                                lambda_render_depth=t.lambda_render_depth, lambda_render_sem=t.lambda_render_sem)


def prob_kd_term(t, teacher_logits: Tensor, student_logits: Tensor, mask: Tensor | None = None) -> Tensor:
    """The ``[train]`` table ``t``'s weighted occupancy-logit KD: ``lambda_prob_kd`` x :func:`prob_kd_loss`
    at its temperature, axis and reduction, on (B, C+1, X, Y, Z) teacher and student logits, over the
    (B, X, Y, Z) voxels of ``mask`` (None: all)."""
    return t.lambda_prob_kd * prob_kd_loss(teacher_logits, student_logits, t.prob_kd_temperature, mask=mask,
                                           axis=t.prob_kd_axis, reduction=t.prob_kd_reduction)


def rendered_losses(distill: RenderedDistillation, cfg: ModelConfig, batch: dict, teacher_logits: Tensor | None,
                    student_logits: Tensor, generator: torch.Generator) -> dict[str, Tensor]:
    """``distill``'s losses on a batch: rays among the LiDAR pixels when ``[train] ray_pixels = "lidar"``,
    and the LiDAR depth/class targets when the render supervision is on (:func:`lidar_pixel_maps`)."""
    t, s = cfg.train, cfg.student
    lidar_depth = lidar_class = mask = None
    img_aug, hw = render_grid(batch, t.render_scale)
    if t.ray_pixels == "lidar" or distill.lambda_render_depth > 0 or distill.lambda_render_sem > 0:
        lidar_depth, lidar_class = lidar_pixel_maps(batch, (s.depth_min, s.depth_max), t.render_scale, (img_aug, hw))
        mask = lidar_depth > 0 if t.ray_pixels == "lidar" else None
    segments = batch.get("segments")
    return distill(teacher_logits, student_logits, batch["K"], batch["cam2ego"], hw, img_aug, batch["bda"],
                   segments=None if segments is None else segments_on_grid(segments, hw), pixel_mask=mask,
                   generator=generator, lidar_depth=lidar_depth, lidar_class=lidar_class)


def oracle_logits(labels: Tensor, num_classes: int, margin: float = 10.0) -> Tensor:
    """(B, X, Y, Z) labels -> (B, C+1, X, Y, Z) logits: +margin for the label, -margin elsewhere."""
    onehot = torch.nn.functional.one_hot(labels.long(), num_classes).permute(0, 4, 1, 2, 3).float()
    return margin * (2 * onehot - 1)


def b_size(batch: dict) -> int:
    return int(batch["images"].shape[0])


def predict_logits(model: torch.nn.Module, stage: str, batch: dict) -> Tensor:
    """(B, C+1, X, Y, Z) logits of a teacher (stage "teacher") or a student."""
    with torch.no_grad():
        out = model(batch["points"], **camera_inputs(batch)) if stage == "teacher" else model(**student_inputs(model, batch))
    return out["logits"]


def predict_at_points(logits: Tensor, points: Tensor, grid) -> Tensor:
    """Lidarseg prediction (1..16) of each point: the most likely of the 16 evaluation classes
    (Occ3D 1..16) in the voxel the point falls in. logits (C+1, X, Y, Z), points (P, 3)."""
    idx, _ = grid.voxel_index(points)
    return logits[1:17, idx[:, 0], idx[:, 1], idx[:, 2]].argmax(0) + 1
