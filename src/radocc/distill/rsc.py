"""Rendered semantic consistency (paper Eq. 6-8; DESIGN.md "Distillation losses").

SAD: within each view, the rendered semantics S (R_view, C) of the sampled rays are mean-pooled per
segment (segment id -1 = no segment; segments with no sampled ray do not exist for the loss), giving
E in R^{M x C}. The per-class affinity is C_ijr = E_ir E_jr / (|E_i| |E_j|) and

    L_sad(view) = sum_r sum_i sum_j (C^T_ijr - C^S_ijr)^2 / (C M^2),

averaged over the views that have at least one segment. L_rsc = L_sad + omega KL(softmax S^T ||
softmax S^S), the KL averaged over rays. Everything is computed in float32 whatever the input dtype.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from radocc.distill.rdc import weighted_ray_mean

__all__ = [
    "segment_embeddings",
    "segment_affinity",
    "sad_loss",
    "semantic_kl_loss",
    "rsc_loss",
    "SADLoss",
    "SemanticKLLoss",
    "RSCLoss",
]


def segment_embeddings(semantics: Tensor, segment_ids: Tensor, view_ids: Tensor) -> tuple[Tensor, Tensor]:
    """Mean-pool rendered semantics per (view, segment).

    Args:
        semantics: (R, C) rendered semantics of the sampled rays.
        segment_ids: (R,) int segment of each ray's pixel in its view; -1 = no segment.
        view_ids: (R,) int view of each ray (e.g. ``batch * num_cams + cam``).
    Returns:
        embeddings: (G, C) mean semantics of each (view, segment) group that has a ray;
        group_view: (G,) the view of each group, sorted.
    """
    keep = segment_ids >= 0
    sem, seg, view = semantics[keep].float(), segment_ids[keep].long(), view_ids[keep].long()
    if sem.shape[0] == 0:
        return semantics.new_zeros(0, semantics.shape[1], dtype=torch.float32), view
    key = view * (int(seg.max()) + 1) + seg
    uniq, inv = torch.unique(key, return_inverse=True)
    counts = torch.bincount(inv, minlength=uniq.numel()).to(sem.dtype)
    emb = sem.new_zeros(uniq.numel(), sem.shape[1]).index_add(0, inv, sem) / counts[:, None]
    return emb, uniq // (int(seg.max()) + 1)


def segment_affinity(embeddings: Tensor) -> Tensor:
    """(M, C) segment embeddings -> (C, M, M) affinities C_ijr = E_ir E_jr / (|E_i| |E_j|)."""
    e = F.normalize(embeddings, dim=-1, eps=1e-8)
    return e.t()[:, :, None] * e.t()[:, None, :]


def sad_loss(
    semantics_teacher: Tensor, semantics_student: Tensor, segment_ids: Tensor, view_ids: Tensor
) -> Tensor:
    """Segment-guided affinity distillation.

    Args:
        semantics_teacher, semantics_student: (R, C) rendered semantics on the same rays.
        segment_ids: (R,) int, -1 = no segment. view_ids: (R,) int.
    Returns:
        () mean over views with >= 1 segment of sum (C^T - C^S)^2 / (C M^2); 0 if there is none.
    """
    if semantics_teacher.shape != semantics_student.shape:
        raise ValueError(
            f"teacher and student semantics must match, got {tuple(semantics_teacher.shape)} "
            f"and {tuple(semantics_student.shape)}"
        )
    if segment_ids.shape != semantics_student.shape[:1] or view_ids.shape != segment_ids.shape:
        raise ValueError(f"segment_ids and view_ids must be (R,) = ({semantics_student.shape[0]},)")
    et, gv = segment_embeddings(semantics_teacher.detach(), segment_ids, view_ids)
    es, _ = segment_embeddings(semantics_student, segment_ids, view_ids)
    if es.shape[0] == 0:
        return semantics_student.float().sum() * 0.0
    c = es.shape[1]
    losses = []
    for v in torch.unique(gv):
        m = gv == v
        at, as_ = segment_affinity(et[m]), segment_affinity(es[m])
        n = int(m.sum())
        losses.append(((at - as_) ** 2).sum() / (c * n * n))
    return torch.stack(losses).mean()


def semantic_kl_loss(semantics_teacher: Tensor, semantics_student: Tensor, reduction: str = "ray",
                     ray_weights: Tensor | None = None) -> Tensor:
    """KL(softmax S^T || softmax S^S) over classes, averaged over rays. (R, C) each -> ().

    ``reduction="bin"`` divides by C as well (the mean over all (ray, class) terms, as
    ``F.kl_div(reduction="mean")`` in the authors' code); ``"ray"`` is DESIGN.md's per-ray mean.
    ``ray_weights`` (R,), non-negative, or None: the mean over rays becomes sum_r w_r KL_r / sum_r w_r.
    """
    if reduction not in ("ray", "bin"):
        raise ValueError(f"kl reduction must be one of ('ray', 'bin'), got {reduction!r}")
    log_p = F.log_softmax(semantics_teacher.detach().float(), dim=-1)
    log_q = F.log_softmax(semantics_student.float(), dim=-1)
    if log_q.shape[0] == 0:
        return log_q.sum() * 0.0
    kl = weighted_ray_mean((log_p.exp() * (log_p - log_q)).sum(-1), ray_weights)
    return kl / log_q.shape[1] if reduction == "bin" else kl


def rsc_loss(
    semantics_teacher: Tensor,
    semantics_student: Tensor,
    segment_ids: Tensor,
    view_ids: Tensor,
    omega: float = 1.0,
) -> Tensor:
    """L_rsc = L_sad + omega * KL(softmax S^T || softmax S^S) (paper Eq. 8)."""
    return sad_loss(semantics_teacher, semantics_student, segment_ids, view_ids) + omega * semantic_kl_loss(
        semantics_teacher, semantics_student
    )


class SADLoss(nn.Module):
    """Module wrapper of :func:`sad_loss`."""

    def forward(self, semantics_teacher, semantics_student, segment_ids, view_ids):
        return sad_loss(semantics_teacher, semantics_student, segment_ids, view_ids)


class SemanticKLLoss(nn.Module):
    """Module wrapper of :func:`semantic_kl_loss`."""

    def __init__(self, reduction: str = "ray") -> None:
        super().__init__()
        if reduction not in ("ray", "bin"):
            raise ValueError(f"kl reduction must be one of ('ray', 'bin'), got {reduction!r}")
        self.reduction = reduction

    def forward(self, semantics_teacher, semantics_student):
        return semantic_kl_loss(semantics_teacher, semantics_student, self.reduction)


class RSCLoss(nn.Module):
    """Module wrapper of :func:`rsc_loss`."""

    def __init__(self, omega: float = 1.0) -> None:
        super().__init__()
        self.omega = omega

    def forward(self, semantics_teacher, semantics_student, segment_ids, view_ids):
        return rsc_loss(semantics_teacher, semantics_student, segment_ids, view_ids, self.omega)
