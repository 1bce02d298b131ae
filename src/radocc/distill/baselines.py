"""The paper's baseline distillers (Tables 4 and 5; DESIGN.md).

- Hinton KD on voxel class probabilities: KL(softmax(t / T) || softmax(s / T)) over the class axis
  (never over a spatial axis), times T^2, averaged over (masked) voxels.
- Feature KD: MSE between volume features, with an optional 1x1x1 conv adapter on the student.
- BEVDistill-style: probability KD + feature KD (the paper replaces BEVDistill's sparse
  instance distillation with logits distillation, as there are no boxes).
- RDC(-): scale-invariant log loss (Eigen et al.) between rendered depth maps.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "prob_kd_loss", "feature_kd_loss", "silog_loss", "PROB_KD_AXES",
    "ProbKDLoss", "FeatureKDLoss", "BEVDistillLoss", "SILogLoss",
]


def _masked_mean(values: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return values.mean()
    m = mask.to(values.dtype)
    return (values * m).sum() / m.sum().clamp(min=1.0)


PROB_KD_AXES = ("class", "x")


def prob_kd_loss(
    logits_teacher: Tensor, logits_student: Tensor, temperature: float = 1.0, mask: Tensor | None = None,
    axis: str = "class", reduction: str = "sum",
) -> Tensor:
    """Hinton KD on voxel class probabilities (and the authors' occupancy-logit KD).

    Args:
        logits_teacher, logits_student: (B, C, X, Y, Z) class logits (class axis 1).
        temperature: T > 0; the loss is multiplied by T^2 as Hinton et al. (and mmdet) do.
        mask: optional (B, X, Y, Z) bool, voxels that count (``axis="class"`` only).
        axis: ``"class"``: softmax over the classes (Hinton, DESIGN.md). ``"x"``: softmax along the
            grid's x axis, which is what the authors' code computes: mmdet's
            ``KnowledgeDistillationKLDivLoss`` applies its softmax to dim 1 of their (B, X, Y, Z, C)
            logits. Reproduced as an option, documented as their bug.
        reduction: over the softmax axis, ``"sum"`` (the KL) or ``"mean"`` (mmdet's ``.mean(1)``).
    Returns:
        () the mean over (masked) voxels (``"class"``) or over every other entry (``"x"``: B, Y, Z, C)
        of the KL, times T^2.
    """
    if logits_teacher.shape != logits_student.shape:
        raise ValueError(f"logits must match, got {tuple(logits_teacher.shape)} and {tuple(logits_student.shape)}")
    if axis not in PROB_KD_AXES:
        raise ValueError(f"prob KD axis must be one of {PROB_KD_AXES}, got {axis!r}")
    if reduction not in ("sum", "mean"):
        raise ValueError(f"prob KD reduction must be 'sum' or 'mean', got {reduction!r}")
    if not (temperature > 0 and math.isfinite(temperature)):
        raise ValueError(f"prob KD temperature must be a finite number > 0, got {temperature}")
    dim = 1 if axis == "class" else 2
    log_p = F.log_softmax(logits_teacher.detach().float() / temperature, dim=dim)
    log_q = F.log_softmax(logits_student.float() / temperature, dim=dim)
    terms = log_p.exp() * (log_p - log_q)
    kl = terms.sum(dim=dim) if reduction == "sum" else terms.mean(dim=dim)
    if axis == "x":
        if mask is not None:
            raise ValueError("a voxel mask needs axis='class' (the x-axis form reduces over voxels)")
        return kl.mean() * temperature**2
    return _masked_mean(kl, mask) * temperature**2


def feature_kd_loss(features_teacher: Tensor, features_student: Tensor, mask: Tensor | None = None) -> Tensor:
    """MSE between volume features (B, F, X, Y, Z) of equal shape, averaged over (masked) voxels."""
    if features_teacher.shape != features_student.shape:
        raise ValueError(
            f"features must match (use an adapter), got {tuple(features_teacher.shape)} and "
            f"{tuple(features_student.shape)}"
        )
    se = (features_student.float() - features_teacher.detach().float()).pow(2).mean(dim=1)
    return _masked_mean(se, mask)


def silog_loss(
    depth_teacher: Tensor, depth_student: Tensor, valid: Tensor | None = None, variance_focus: float = 0.85,
    min_depth: float = 1e-3,
) -> Tensor:
    """Scale-invariant log loss: sqrt(mean(g^2) - lambda mean(g)^2), g = log d_S - log d_T.

    Args:
        depth_teacher, depth_student: (R,) rendered depths. valid: (R,) bool rays that count (e.g.
            where the teacher's ray terminates); depths below ``min_depth`` never count.
    """
    ok = (depth_teacher > min_depth) & (depth_student.detach() > min_depth)
    if valid is not None:
        ok = ok & valid
    if not ok.any():
        return depth_student.float().sum() * 0.0
    g = torch.log(depth_student[ok].float()) - torch.log(depth_teacher[ok].detach().float())
    return torch.sqrt((g.pow(2).mean() - variance_focus * g.mean().pow(2)).clamp(min=1e-12))


class ProbKDLoss(nn.Module):
    """Module wrapper of :func:`prob_kd_loss`."""

    def __init__(self, temperature: float = 1.0, axis: str = "class", reduction: str = "sum") -> None:
        super().__init__()
        self.temperature, self.axis, self.reduction = temperature, axis, reduction

    def forward(self, logits_teacher, logits_student, mask=None):
        return prob_kd_loss(logits_teacher, logits_student, self.temperature, mask, self.axis, self.reduction)


class FeatureKDLoss(nn.Module):
    """Feature MSE with an optional learnable 1x1x1 adapter from student to teacher channels."""

    def __init__(self, student_channels: int | None = None, teacher_channels: int | None = None) -> None:
        super().__init__()
        self.adapter = (
            nn.Conv3d(student_channels, teacher_channels, kernel_size=1)
            if student_channels is not None and teacher_channels is not None
            else None
        )

    def forward(self, features_teacher, features_student, mask=None):
        if self.adapter is not None:
            features_student = self.adapter(features_student)
        return feature_kd_loss(features_teacher, features_student, mask)


class BEVDistillLoss(nn.Module):
    """BEVDistill-style: prob KD + feature KD, each with its weight."""

    def __init__(self, temperature: float = 1.0, prob_weight: float = 1.0, feature_weight: float = 1.0,
                 student_channels: int | None = None, teacher_channels: int | None = None) -> None:
        super().__init__()
        self.prob = ProbKDLoss(temperature)
        self.feature = FeatureKDLoss(student_channels, teacher_channels)
        self.prob_weight, self.feature_weight = prob_weight, feature_weight

    def forward(self, logits_teacher, logits_student, features_teacher, features_student, mask=None):
        return self.prob_weight * self.prob(logits_teacher, logits_student, mask) + self.feature_weight * self.feature(
            features_teacher, features_student, mask
        )


class SILogLoss(nn.Module):
    """Module wrapper of :func:`silog_loss`."""

    def __init__(self, variance_focus: float = 0.85) -> None:
        super().__init__()
        self.variance_focus = variance_focus

    def forward(self, depth_teacher, depth_student, valid=None):
        return silog_loss(depth_teacher, depth_student, valid, self.variance_focus)
