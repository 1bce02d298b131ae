"""Evaluation metrics: Occ3D dense mIoU and nuScenes-lidarseg sparse mIoU (confusion-matrix based,
all-reducible across processes)."""
from radocc.metrics.occupancy import (
    LIDARSEG_CLASSES,
    LidarSegMetric,
    OccupancyMetric,
    confusion_matrix,
    iou_from_confusion,
)

__all__ = ["confusion_matrix", "iou_from_confusion", "OccupancyMetric", "LidarSegMetric", "LIDARSEG_CLASSES"]
