import math

import numpy as np
import pytest
import torch

from radocc.classes import FREE
from radocc.metrics.rayiou import RayIoU, first_hits, lidar_ray_directions, scene_lidar_origins
from radocc.ops import VoxelGrid


def _march(vol: np.ndarray, grid: VoxelGrid, o: np.ndarray, d: np.ndarray, step: float = 1e-4, t_max: float = 12.0):
    """Brute force: walk the ray in 0.1 mm steps; first step whose voxel is occupied."""
    lo, vs = np.array(grid.lower), np.array(grid.voxel_size)
    t = np.arange(0.0, t_max, step)
    p = o[None] + t[:, None] * d[None]
    c = np.floor((p - lo) / vs).astype(int)
    inside = ((c >= 0) & (c < np.array(vol.shape))).all(1)
    lab = np.full(len(t), FREE)
    lab[inside] = vol[c[inside, 0], c[inside, 1], c[inside, 2]]
    k = np.flatnonzero(lab != FREE)
    return (t[k[0]], int(lab[k[0]])) if len(k) else (math.inf, FREE)


def test_sparseocc_ray_pattern():
    d = lidar_ray_directions()
    assert d.shape == (39 * 360, 3)  # 10 pitches atan-spaced + 29 continued up to 0.21 rad
    assert torch.allclose(d.norm(dim=1), torch.ones(len(d)))
    pitch = torch.asin(d[::360, 2])
    assert pitch[0].item() == pytest.approx(-math.pi / 4, abs=1e-6) and pitch[-1].item() > 0.21 > pitch[-2].item()


def test_first_hit_equals_a_brute_force_march():
    g = torch.Generator().manual_seed(0)
    grid = VoxelGrid((-4.0, -4.0, -1.0), (4.0, 4.0, 2.2), (0.4, 0.4, 0.8))
    vol = torch.full(grid.shape, FREE, dtype=torch.long)
    blobs = torch.rand(grid.shape, generator=g) < 0.04
    vol[blobs] = torch.randint(0, 17, (int(blobs.sum()),), generator=g)
    vol[:, :, 0] = 11  # ground
    vol[9:11, 9:11, :] = FREE  # the origins sit in free space
    origins = torch.tensor([[0.1, -0.05, 0.9], [0.3, 0.2, 0.7]])
    dirs = lidar_ray_directions(azimuth_step_deg=20.0)
    depth, (cls,) = first_hits([vol], grid, origins, dirs)
    o = origins.double().repeat_interleave(len(dirs), 0).numpy()
    d = dirs.double().repeat(len(origins), 1).numpy()
    hits = 0
    for r in range(len(o)):
        t_ref, c_ref = _march(vol.numpy(), grid, o[r], d[r])
        assert int(cls[r]) == c_ref
        if math.isfinite(t_ref):
            hits += 1
            assert abs(depth[0, r].item() - t_ref) < 2e-4
        else:
            assert math.isinf(depth[0, r].item())
    assert hits > len(o) // 2


def test_rayiou_perfect_shifted_and_empty_predictions():
    grid = VoxelGrid((-8.0, -8.0, -1.0), (8.0, 8.0, 3.0), (0.4, 0.4, 0.4))
    gt = torch.full(grid.shape, FREE, dtype=torch.long)
    gt[:, :, 0] = 11
    gt[30:34, :, 1:] = 4  # a wall of class 4, 4 m ahead, across the whole grid, above the origin
    origins = torch.tensor([[0.0, 0.0, 1.8]])
    m = RayIoU(grid, azimuth_step_deg=5.0)
    m.update(gt, gt, origins)
    res = m.compute()
    assert res["rayiou"] == pytest.approx(100.0)
    assert math.isnan(res["iou"]["1"]["bus"])  # absent from both: NaN, skipped
    # The wall moved 1.2 m further away: class right, depth off by >= 1.2 m on every ray to it.
    shifted = gt.clone()
    shifted[30:34, :, 1:] = FREE
    shifted[33:37, :, 1:] = 4
    m2 = RayIoU(grid, azimuth_step_deg=5.0)
    m2.update(shifted, gt, origins)
    r2 = m2.compute()
    assert r2["iou"]["1"]["car"] == 0.0 and r2["iou"]["4"]["car"] > 80.0  # only grazing rays err by >= 4 m
    assert r2["iou"]["1"]["driveable_surface"] < 100.0  # ground the old wall hid is now seen
    # Predicting nothing: every class IoU 0 (GT present), RayIoU 0.
    m3 = RayIoU(grid, azimuth_step_deg=5.0)
    m3.update(torch.full_like(gt, FREE), gt, origins)
    assert m3.compute()["rayiou"] == 0.0


def test_rayiou_counts_by_hand():
    # Two classes on two rays: counts TP/(GT + PRED - TP) as SparseOcc's calc_rayiou does.
    grid = VoxelGrid((0.0, -0.5, -0.5), (4.0, 0.5, 0.5), (1.0, 1.0, 1.0))
    gt = torch.full(grid.shape, FREE, dtype=torch.long)
    gt[2, 0, 0] = 4
    pred = gt.clone()
    pred[2, 0, 0] = FREE
    pred[3, 0, 0] = 4  # one voxel (1 m) further
    m = RayIoU(grid, thresholds=(1.0, 2.0))
    m.directions = torch.tensor([[1.0, 0.0, 0.0]])
    m.update(pred, gt, torch.tensor([[0.0, 0.0, 0.0]]))
    res = m.compute()
    assert res["iou"]["1"]["car"] == 0.0  # |3 - 2| = 1 is not < 1
    assert res["iou"]["2"]["car"] == 100.0
    assert res["rayiou"] == 50.0


def test_scene_origins_are_in_the_current_ego_frame():
    def rec(scene, ts, x):
        e2g = np.eye(4)
        e2g[0, 3] = x
        l2e = np.eye(4)
        l2e[:3, 3] = [0.9, 0.0, 1.8]
        return {"scene": scene, "timestamp": ts, "lidar": {"ego2global": e2g.tolist(), "lidar2ego": l2e.tolist()}}

    recs = [rec("a", t, 10.0 * t) for t in range(12)] + [rec("b", 0, 0.0)]
    o = scene_lidar_origins(recs, 5, max_origins=8, xy_bound=39.0)
    # frames 2..8 are within 39 m in x (-30 .. +30); 7 origins, all at z 1.8, own origin at x 0.9
    assert len(o) == 7 and torch.allclose(o[:, 2], torch.full((7,), 1.8))
    assert any(abs(float(x) - 0.9) < 1e-6 for x in o[:, 0])
    assert len(scene_lidar_origins(recs, 0, max_origins=2)) == 2
