"""Rendered depth consistency (paper Eq. 4-5; DESIGN.md "Distillation losses").

The ray termination distribution of a ray with N samples is R = (w_1, ..., w_N, T_{N+1}): the
escaped mass is the last bin, so R sums to 1. L_rdc = mean over rays of KL(R_teacher || R_student).
Teacher and student must be rendered on the same samples (same rays, same sampler), which
:class:`radocc.distill.RenderedDistillation` guarantees.

Variants (``variant=``):

- ``"kl"``: the paper's text and DESIGN.md, with the escaped-mass bin.
- ``"authors"``: the authors' public code exactly (mmdet's ``KnowledgeDistillationKLDivLoss`` on the
  per-sample render weights): per ray p = softmax(w_T / T), q = softmax(w_S / T) over the ray's N
  samples, KL(p || q) averaged over the N bins (``.mean(1)``), times T^2, then the mean over rays. It
  is meant for the ``"fixed"`` sampler, whose rays all have the same N samples with the ones outside
  the box kept at weight 0 (those bins stay in the softmax and the mean). No escaped bin.
- ``"softmax"``: the softmax of the raw weights / T over whatever samples a ray has (the ``voxel`` or
  ``uniform`` sampler keeps only those inside the box), without T^2 and without the escaped bin. It
  was called ``"authors_softmax"`` (that name is still read), but it equals the authors' loss only at
  T = 1 with every sample inside the box and the bin mean.

A student bin can be exactly 0 (a fully opaque sample earlier on the ray) where the teacher's is not;
KL would be infinite there. Both distributions are therefore mixed with the uniform one with weight
``smoothing`` (R <- (1 - s) R + s / (N + 1)), which keeps the loss finite and its gradient non-zero,
and keeps it exactly 0 when teacher and student agree; with the default 1e-6 it changes no value
measurably where the bins are not tiny.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["rdc_loss", "RDCLoss", "RDC_VARIANTS", "KL_REDUCTIONS", "check_rdc_variant"]

RDC_VARIANTS = ("kl", "softmax", "authors")
_LEGACY_VARIANTS = {"authors_softmax": "softmax"}  # configs and checkpoints written before the rename
KL_REDUCTIONS = ("ray", "bin")


def _segment_sum(values: Tensor, ray_indices: Tensor, num_rays: int) -> Tensor:
    return values.new_zeros(num_rays).index_add(0, ray_indices, values)


def weighted_ray_mean(per_ray: Tensor, ray_weights: Tensor | None, valid: Tensor | None = None) -> Tensor:
    """Mean of (R,) per-ray losses over the ``valid`` rays (all if None), each weighted by
    ``ray_weights`` (R,), non-negative, no gradient (None = all 1): sum w_r l_r / sum w_r."""
    r = per_ray.shape[0]
    if ray_weights is not None and ray_weights.shape != (r,):
        raise ValueError(f"ray_weights must be (R,) = ({r},), got {tuple(ray_weights.shape)}")
    if ray_weights is None:  # the plain mean, computed as it always was (bit for bit)
        return per_ray.mean() if valid is None else (per_ray * valid).sum() / valid.sum()
    w = ray_weights.detach().to(per_ray.dtype)
    if valid is not None:
        w = w * valid
    return (per_ray * w).sum() / w.sum().clamp(min=1e-12)


def rdc_loss(
    weights_teacher: Tensor,
    escaped_teacher: Tensor,
    weights_student: Tensor,
    escaped_student: Tensor,
    ray_indices: Tensor,
    num_rays: int | None = None,
    variant: str = "kl",
    temperature: float = 1.0,
    smoothing: float = 1e-6,
    reduction: str = "ray",
    ray_weights: Tensor | None = None,
    num_bins: int | None = None,
) -> Tensor:
    """KL(teacher || student) between ray termination distributions, averaged over rays.

    Args:
        weights_teacher, weights_student: (S,) per-sample weights w_i on the same packed samples.
        escaped_teacher, escaped_student: (R,) escaped mass T_{N+1} of each ray.
        ray_indices: (S,) int64 ray of each sample (non-decreasing).
        num_rays: R (defaults to ``escaped_teacher.shape[0]``).
        variant: ``"kl"`` (the paper's definition, with the escaped-mass bin), ``"authors"`` (the
            authors' code: tempered softmax over the ray's samples, bin mean, times T^2) or
            ``"softmax"`` (tempered softmax, no T^2); see the module docstring.
        temperature: T of ``"authors"`` and ``"softmax"`` (> 0).
        smoothing: uniform mixing weight of both distributions (see module docstring).
        reduction: ``"ray"`` (DESIGN.md: the mean over rays of each ray's KL) or ``"bin"``: each
            ray's KL divided by its number of bins (N + 1, or N for ``"softmax"``) before the
            mean, i.e. the mean over all (ray, bin) terms, as ``F.kl_div(reduction="mean")`` and
            mmdet's ``KnowledgeDistillationKLDivLoss`` (``.mean(1)``) compute it in the authors' code.
            The paper's loss weights were set with that convention. ``"authors"`` always takes the
            bin mean (it is part of its definition).
        ray_weights: (R,) non-negative weight of each ray, or None (all 1): the mean over rays becomes
            sum_r w_r KL_r / sum_r w_r over the rays that have a sample (see
            :func:`radocc.distill.ray_class_weights`).
        num_bins: None (each ray's bins are its samples) or N: every ray has N sample bins, of which
            the samples given are some and the rest have weight exactly 0 in both the teacher and the
            student (the ``"fixed"`` sampler's samples outside the box, left out with
            ``keep_outside=False``). They are counted back in closed form, so the value equals the
            one on all N samples: for the softmax variants each missing bin adds exp(0) = 1 to both
            normalisers and p (log p - log q) = (log n_S - log n_T) / n_T to the KL; for ``"kl"`` it
            adds nothing (p = q) but counts in the smoothing and the bin mean. Every ray is then
            in the mean, also one with no sample given.
    Returns:
        () scalar, the (weighted) mean over rays that have at least one sample (0 if none has), or
        over all rays with ``num_bins``.
    """
    variant = check_rdc_variant(variant, temperature)
    if reduction not in KL_REDUCTIONS:
        raise ValueError(f"kl reduction must be one of {KL_REDUCTIONS}, got {reduction!r}")
    r = escaped_teacher.shape[0] if num_rays is None else num_rays
    if weights_teacher.shape != weights_student.shape or weights_teacher.dim() != 1:
        raise ValueError(
            f"teacher and student weights must be (S,) on the same samples, got "
            f"{tuple(weights_teacher.shape)} and {tuple(weights_student.shape)}"
        )
    wt, ws = weights_teacher.float().detach(), weights_student.float()
    counts = torch.bincount(ray_indices, minlength=r)
    missing = None
    if num_bins is not None:
        if counts.numel() and int(counts.max()) > num_bins:
            raise ValueError(f"num_bins = {num_bins} is below the samples of a ray ({int(counts.max())})")
        missing, counts = num_bins - counts, torch.full_like(counts, num_bins)
    has = counts > 0
    n_valid = has.sum()
    if n_valid == 0:
        return ws.sum() * 0.0
    if variant == "kl":
        et, es = escaped_teacher.float().detach(), escaped_student.float()
        bins = (counts + 1).to(ws.dtype)
        u = smoothing / bins
        u_s = u[ray_indices]
        p, p_esc = (1 - smoothing) * wt + u_s, (1 - smoothing) * et + u
        q, q_esc = (1 - smoothing) * ws + u_s, (1 - smoothing) * es + u
        per_sample = torch.xlogy(p, p) - torch.xlogy(p, q)
        kl = _segment_sum(per_sample, ray_indices, r) + torch.xlogy(p_esc, p_esc) - torch.xlogy(p_esc, q_esc)
    else:
        # float64: with weights in [0, 1] and T = 10 the two log-normalisers agree to ~1e-3 and the KL is
        # their difference minus a mean of the same size, ~1e-6; float32 would lose most of its digits
        zt, zs = wt.double() / temperature, ws.double() / temperature
        # softmax within each ray: the weights are in [0, 1], so exp cannot overflow
        et_, es_ = torch.exp(zt), torch.exp(zs)
        sum_t, sum_s = _segment_sum(et_, ray_indices, r), _segment_sum(es_, ray_indices, r)
        if missing is not None:  # the weight-0 bins not given: exp(0) = 1 each
            sum_t, sum_s = sum_t + missing, sum_s + missing
        log_nt = torch.log(sum_t.clamp(min=1e-30))
        log_ns = torch.log(sum_s.clamp(min=1e-30))
        log_p = zt - log_nt[ray_indices]
        log_q = zs - log_ns[ray_indices]
        kl = _segment_sum(torch.exp(log_p) * (log_p - log_q), ray_indices, r)
        if missing is not None:  # each: p = 1 / n_T, log p - log q = log n_S - log n_T
            kl = kl + missing * torch.exp(-log_nt) * (log_ns - log_nt)
        if variant == "authors":
            kl = kl * temperature**2
        kl = kl.to(ws.dtype)
    if reduction == "bin" or variant == "authors":
        kl = kl / (counts + (1 if variant == "kl" else 0)).clamp(min=1).to(kl.dtype)
    return weighted_ray_mean(kl, ray_weights, has)


def check_rdc_variant(variant: str, temperature: float = 1.0) -> str:
    """The variant's current name (``"authors_softmax"`` is read as ``"softmax"``); refuses an unknown
    one and a temperature that is not a finite number > 0."""
    variant = _LEGACY_VARIANTS.get(variant, variant)
    if variant not in RDC_VARIANTS:
        raise ValueError(f"rdc variant must be one of {RDC_VARIANTS}, got {variant!r}")
    if not (temperature > 0 and math.isfinite(temperature)):
        raise ValueError(f"rdc temperature must be a finite number > 0, got {temperature}")
    return variant


class RDCLoss(nn.Module):
    """Module wrapper of :func:`rdc_loss`."""

    def __init__(self, variant: str = "kl", temperature: float = 1.0, smoothing: float = 1e-6,
                 reduction: str = "ray") -> None:
        super().__init__()
        variant = check_rdc_variant(variant, temperature)
        if reduction not in KL_REDUCTIONS:
            raise ValueError(f"kl reduction must be one of {KL_REDUCTIONS}, got {reduction!r}")
        self.variant, self.temperature, self.smoothing, self.reduction = variant, temperature, smoothing, reduction

    def forward(self, weights_teacher, escaped_teacher, weights_student, escaped_student, ray_indices):
        return rdc_loss(weights_teacher, escaped_teacher, weights_student, escaped_student, ray_indices,
                        variant=self.variant, temperature=self.temperature, smoothing=self.smoothing,
                        reduction=self.reduction)
