"""Occ3D-nuScenes dense mIoU and nuScenes-lidarseg sparse mIoU.

Occ3D: one 18 x 18 confusion matrix (free is a class) accumulated over the whole split from the
voxels inside the evaluation mask (mask_camera by default); IoU_c = TP / (TP + FP + FN); mIoU is
the NaN-mean over the 17 non-free classes, a class absent from both prediction and ground truth
being NaN (skipped).

lidarseg: the 16 evaluation classes (index 1..16; 0 = ignore), predictions looked up at the LiDAR
points; the ignore class's row and column are dropped and mIoU is the NaN-mean over the 16 classes, as
nuscenes-devkit's lidarseg ConfusionMatrix computes it.
"""
from __future__ import annotations

import torch
from torch import Tensor

from radocc.classes import FREE, NUM_CLASSES, OCC3D_CLASSES

LIDARSEG_CLASSES = OCC3D_CLASSES[1:17]  # barrier .. vegetation: lidarseg indices 1..16


def confusion_matrix(pred: Tensor, gt: Tensor, num_classes: int) -> Tensor:
    """(N,) predictions and ground truth in [0, num_classes) -> (num_classes, num_classes) int64
    counts, rows = ground truth, columns = prediction."""
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and ground truth {tuple(gt.shape)} differ in shape")
    pred, gt = pred.reshape(-1).long(), gt.reshape(-1).long()
    for name, t in (("prediction", pred), ("ground truth", gt)):
        if t.numel() and (t.min() < 0 or t.max() >= num_classes):
            raise ValueError(f"{name} labels must be in 0..{num_classes - 1}, got {int(t.min())}..{int(t.max())}")
    return torch.bincount(gt * num_classes + pred, minlength=num_classes**2).view(num_classes, num_classes)


def iou_from_confusion(conf: Tensor) -> Tensor:
    """Per-class IoU = TP / (TP + FP + FN); NaN where the class is in neither prediction nor GT."""
    conf = conf.double()
    tp = conf.diag()
    denom = conf.sum(0) + conf.sum(1) - tp
    return torch.where(denom > 0, tp / denom.clamp(min=1), torch.full_like(tp, float("nan")))


class _ConfusionMetric:
    """A confusion matrix that can be summed over torch.distributed processes."""

    def __init__(self, num_classes: int) -> None:
        self.confusion = torch.zeros(num_classes, num_classes, dtype=torch.long)

    def all_reduce(self) -> None:
        """Sum the confusion matrices of all processes (no-op without torch.distributed)."""
        import torch.distributed as dist

        if dist.is_available() and dist.is_initialized():
            c = self.confusion.clone()
            dist.all_reduce(c)
            self.confusion = c


class OccupancyMetric(_ConfusionMetric):
    """Occ3D dense mIoU over a split (``update`` per batch, ``compute`` at the end)."""

    def __init__(self, num_classes: int = NUM_CLASSES, free_index: int = FREE) -> None:
        super().__init__(num_classes)
        self.num_classes, self.free_index = num_classes, free_index

    def update(self, pred: Tensor, gt: Tensor, mask: Tensor | None = None) -> None:
        """pred, gt: (B, X, Y, Z) labels; mask: (B, X, Y, Z) bool voxels to count (e.g. mask_camera)."""
        if mask is not None:
            if mask.shape != gt.shape:
                raise ValueError(f"mask {tuple(mask.shape)} must match the labels {tuple(gt.shape)}")
            pred, gt = pred[mask.bool()], gt[mask.bool()]
        self.confusion += confusion_matrix(pred.cpu(), gt.cpu(), self.num_classes)

    def compute(self) -> dict:
        iou = iou_from_confusion(self.confusion)
        keep = [c for c in range(self.num_classes) if c != self.free_index]
        sem = iou[keep]
        return {"miou": float(torch.nanmean(sem)) * 100, "iou": {OCC3D_CLASSES[c]: float(iou[c]) * 100 for c in range(self.num_classes)},
                "voxels": int(self.confusion.sum())}


class LidarSegMetric(_ConfusionMetric):
    """nuScenes-lidarseg mIoU over the 16 classes, computed as nuscenes-devkit's ConfusionMatrix does:
    the ignore class (0) has its row and column zeroed, IoU = TP / union (NaN when the union is
    empty), mIoU = NaN-mean over classes 1..16."""

    def __init__(self) -> None:
        super().__init__(17)

    def update(self, pred: Tensor, gt: Tensor) -> None:
        """pred, gt: (P,) lidarseg labels 0..16 of the points of one or more samples."""
        conf = confusion_matrix(pred.cpu(), gt.cpu(), 17)
        conf[0, :] = 0
        conf[:, 0] = 0
        self.confusion += conf

    def compute(self) -> dict:
        iou = iou_from_confusion(self.confusion)[1:]
        return {"miou": float(torch.nanmean(iou)) * 100, "iou": {n: float(v) * 100 for n, v in zip(LIDARSEG_CLASSES, iou)},
                "points": int(self.confusion.sum())}
