"""Density and semantics from an occupancy head (DESIGN.md, "Volume rendering").

Two modes turn logits (B, C+1, X, Y, Z) with a ``free`` class into a density volume sigma (per metre):

- ``"softplus"``: sigma = softplus(-logit_free), as the authors' code does.
- ``"prob"``: sigma = -ln(1 - p_occ) / voxel_size with p_occ = 1 - softmax(logits)[free], so that
  crossing one full voxel of occupancy probability p gives alpha = p. Computed as
  ``-log_softmax(logits)[free] / voxel_size``, which is finite and smooth for any logits.

Both are functions of the logits, so gradients reach the head. The semantics that get rendered are
the logits of the non-free classes.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["density_from_logits", "semantics_from_logits", "density_from_labels", "DENSITY_MODES"]

DENSITY_MODES = ("softplus", "prob")


def density_from_logits(
    logits: Tensor, mode: str = "prob", free_index: int = -1, voxel_size: float = 0.4
) -> Tensor:
    """Density volume from occupancy logits.

    Args:
        logits: (B, C+1, X, Y, Z) class logits, one of them ``free``.
        mode: ``"prob"`` or ``"softplus"`` (see module docstring).
        free_index: channel of the free class (Occ3D: 17, the last).
        voxel_size: metres; only used by ``"prob"``.
    Returns:
        sigma: (B, X, Y, Z) non-negative density per metre, same dtype as logits.
    """
    if logits.dim() != 5:
        raise ValueError(f"logits must be (B, C+1, X, Y, Z), got {tuple(logits.shape)}")
    if mode == "softplus":
        return F.softplus(-logits[:, free_index])
    if mode == "prob":
        return -F.log_softmax(logits, dim=1)[:, free_index] / voxel_size
    raise ValueError(f"density mode must be one of {DENSITY_MODES}, got {mode!r}")


def semantics_from_logits(logits: Tensor, free_index: int = -1) -> Tensor:
    """The non-free class logits, (B, C+1, X, Y, Z) -> (B, C, X, Y, Z)."""
    c = logits.shape[1]
    free = free_index % c
    keep = [i for i in range(c) if i != free]
    if keep == list(range(c - 1)):
        return logits[:, : c - 1]
    return logits[:, keep]


def density_from_labels(labels: Tensor, free_label: int = 17, sigma: float = 1e4) -> Tensor:
    """Hard density from a label volume: ``sigma`` where occupied, 0 where free.

    Args:
        labels: (B, X, Y, Z) or (X, Y, Z) integer labels.
    Returns:
        (same shape) float32 density per metre.
    """
    return (labels != free_label).to(torch.float32) * sigma
