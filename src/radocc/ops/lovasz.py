"""Lovasz-softmax (Berman, Triki, Blaschko, CVPR 2018): a convex surrogate of the per-class Jaccard
loss, which TPVFormer adds to the cross-entropy for lidarseg. Written here because no maintained
package provides it; it is the paper's Alg. 1 for the "present classes" average."""
from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["lovasz_softmax", "lovasz_grad"]


def lovasz_grad(gt_sorted: Tensor) -> Tensor:
    """Gradient of the Lovasz extension of the Jaccard loss w.r.t. errors sorted in decreasing order.

    gt_sorted: (P,) or (P, K) float, 1 where the point is of the class, in the order of the sorted
    errors (one column per class).
    """
    gts = gt_sorted.sum(0)
    intersection = gts - gt_sorted.cumsum(0)
    union = gts + (1 - gt_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    if len(gt_sorted) > 1:
        jaccard = torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]])
    return jaccard


def lovasz_softmax(probs: Tensor, labels: Tensor, ignore: int | None = None) -> Tensor:
    """Mean over the classes present in ``labels`` of the Lovasz hinge of their Jaccard loss.

    Args:
        probs: (P, C) class probabilities (softmax outputs).
        labels: (P,) int in [0, C), or ``ignore``.
    Returns:
        scalar; 0 (connected to ``probs``) when no point is left.
    """
    if probs.dim() != 2 or labels.shape != probs.shape[:1]:
        raise ValueError(f"probs must be (P, C) and labels (P,), got {tuple(probs.shape)} and {tuple(labels.shape)}")
    if ignore is not None:
        keep = labels != ignore
        probs, labels = probs[keep], labels[keep]
    if len(labels) == 0:
        return probs.sum() * 0.0
    present = torch.bincount(labels, minlength=probs.shape[1]).nonzero().squeeze(1)  # no sort, unlike unique
    fg = (labels[:, None] == present[None]).to(probs.dtype)  # (P, K): one column per present class
    errors = (fg - probs[:, present]).abs()
    errors_sorted, perm = torch.sort(errors, dim=0, descending=True)  # every class in one sort
    return (errors_sorted * lovasz_grad(fg.gather(0, perm))).sum(0).mean()
