import math

import numpy as np
import pytest
import torch

from radocc.metrics import LidarSegMetric, OccupancyMetric, confusion_matrix, iou_from_confusion


def test_hand_made_confusion_case():
    gt = torch.tensor([0, 0, 1, 1, 2, 2, 2])
    pred = torch.tensor([0, 1, 1, 1, 2, 2, 0])
    conf = confusion_matrix(pred, gt, 4)
    assert conf.tolist() == [[1, 1, 0, 0], [0, 2, 0, 0], [1, 0, 2, 0], [0, 0, 0, 0]]
    iou = iou_from_confusion(conf)
    assert iou[0].item() == pytest.approx(1 / 3) and iou[1].item() == pytest.approx(2 / 3)
    assert iou[2].item() == pytest.approx(2 / 3) and math.isnan(iou[3].item())  # absent from both: NaN


def test_occ3d_miou_equals_an_independent_bincount_implementation():
    g = torch.Generator().manual_seed(0)
    m = OccupancyMetric()
    all_p, all_g = [], []
    for _ in range(3):
        gt = torch.randint(0, 18, (2, 10, 10, 4), generator=g)
        gt[gt == 5] = 17  # class 5 never in GT
        pred = torch.where(torch.rand(gt.shape, generator=g) < 0.6, gt, torch.randint(0, 18, gt.shape, generator=g))
        pred[pred == 9] = 17  # class 9 never predicted
        mask = torch.rand(gt.shape, generator=g) < 0.7
        m.update(pred, gt, mask)
        all_p.append(pred[mask].numpy())
        all_g.append(gt[mask].numpy())
    p, t = np.concatenate(all_p), np.concatenate(all_g)
    ious = []
    for c in range(17):
        inter = np.sum((p == c) & (t == c))
        union = np.sum((p == c) | (t == c))
        ious.append(inter / union if union else np.nan)
    out = m.compute()
    assert out["miou"] == pytest.approx(100 * np.nanmean(ious), rel=1e-12)
    assert out["voxels"] == len(p)


def test_real_label_file_scores_100_against_itself(occ3d_sample):
    sem = torch.from_numpy(occ3d_sample["semantics"]).long()[None]
    mask = torch.from_numpy(occ3d_sample["mask_camera"]).bool()[None]
    m = OccupancyMetric()
    m.update(sem, sem, mask)
    out = m.compute()
    assert out["miou"] == pytest.approx(100.0)
    present = set(torch.unique(sem[mask]).tolist()) - {17}
    assert all(math.isnan(v) for k, v in out["iou"].items() if k != "free" and list(out["iou"]).index(k) not in present)


def test_lidarseg_miou_equals_nuscenes_devkit():
    from nuscenes.eval.lidarseg.utils import ConfusionMatrix

    g = torch.Generator().manual_seed(1)
    ours, ref = LidarSegMetric(), ConfusionMatrix(17, ignore_idx=0)
    for _ in range(3):
        gt = torch.randint(0, 17, (500,), generator=g)
        gt[gt == 4] = 7  # one class absent
        pred = torch.where(torch.rand(500, generator=g) < 0.7, gt, torch.randint(1, 17, (500,), generator=g))
        pred[pred == 0] = 3  # predictions are never the ignore class (the devkit requires 1..16)
        ours.update(pred, gt)
        ref.update(gt.numpy(), pred.numpy())
    assert ours.compute()["miou"] == pytest.approx(100 * ref.get_mean_iou(), rel=1e-6)


def test_bad_labels_are_refused():
    with pytest.raises(ValueError, match="labels must be in 0..17"):
        confusion_matrix(torch.tensor([18]), torch.tensor([0]), 18)
    with pytest.raises(ValueError, match="differ in shape"):
        confusion_matrix(torch.tensor([1, 2]), torch.tensor([0]), 18)
    with pytest.raises(ValueError, match="mask"):
        OccupancyMetric().update(torch.zeros(1, 2, 2, 2), torch.zeros(1, 2, 2, 2), torch.ones(1, 2, 2))
