import math
import sys

import numpy as np
import pytest
import torch

from radocc.classes import FREE
from radocc.metrics.rayiou import RayIoU, first_hits, lidar_ray_directions, scene_lidar_origins
from radocc.ops import VoxelGrid


def _kernel_walk(vol: np.ndarray, lower, voxel: float, o: np.ndarray, d32: np.ndarray):
    """Scalar transcription of SparseOcc's ``render_forward_cuda_kernel`` (lib/dvr/dvr.cu) for one ray,
    with the ray built as ``loaders/ray_metrics.py`` builds it. Returns (metres as float32, class)."""
    lo = np.asarray(lower, dtype=np.float64)
    scaler = np.float64(np.float32(voxel))
    xo, yo, zo = (float(c) for c in np.float32((o - lo) / scaler))
    xe, ye, ze = (float(c) for c in np.float32((o + d32.astype(np.float64) - lo) / scaler))
    vx, vy, vz = int(xo), int(yo), int(zo)
    rx, ry, rz = xe - xo, ye - yo, ze - zo
    gt_d = math.sqrt(rx * rx + ry * ry + rz * rz)
    dx, dy, dz = rx / gt_d, ry / gt_d, rz / gt_d
    sx, sy, sz = (1 if dx >= 0 else -1), (1 if dy >= 0 else -1), (1 if dz >= 0 else -1)
    big = sys.float_info.max
    tmx = (vx + (0 if sx < 0 else 1) - xo) / dx if dx != 0 else big
    tmy = (vy + (0 if sy < 0 else 1) - yo) / dy if dy != 0 else big
    tmz = (vz + (0 if sz < 0 else 1) - zo) / dz if dz != 0 else big
    tdx = sx / dx if dx != 0 else big
    tdy = sy / dy if dy != 0 else big
    tdz = sz / dz if dz != 0 else big
    X, Y, Z = vol.shape
    path, dist = [], []
    was_inside, step = False, 0
    while True:
        inside = 0 <= vx < X and 0 <= vy < Y and 0 <= vz < Z
        if inside:
            was_inside = True
            cur = (vx, vy, vz)
        elif was_inside:
            break
        if tmx < tmy:
            if tmx < tmz:
                _d, vx, tmx = tmx, vx + sx, tmx + tdx
            else:
                _d, vz, tmz = tmz, vz + sz, tmz + tdz
        else:
            if tmy < tmz:
                _d, vy, tmy = tmy, vy + sy, tmy + tdy
            else:
                _d, vz, tmz = tmz, vz + sz, tmz + tdz
        if inside:
            path.append(cur)
            dist.append(_d)
        step += 1
        if step > 1000:
            break
    exp_d, hit = dist[-1], path[-1]
    for p, dd in zip(path, dist):
        if vol[p] != FREE:
            exp_d, hit = dd, p
            break
    return np.float32(np.float32(exp_d) * np.float32(voxel)), int(vol[hit])


def _edge_rays():
    """Directions through voxel edges and corners: azimuths at multiples of 45 degrees, pitches with
    tan = -1/k and +1/k (and level, and straight down)."""
    dirs = []
    for az in np.deg2rad(np.arange(0, 360, 45)):
        for tan_p in [0.0] + [s / k for k in (1, 2, 3, 4, 5, 8) for s in (-1, 1)]:
            p = math.atan(tan_p)
            dirs.append((math.cos(p) * math.cos(az), math.cos(p) * math.sin(az), math.sin(p)))
    dirs.append((0.0, 0.0, -1.0))
    return torch.tensor(dirs, dtype=torch.float32)


def _random_volume(shape, seed, density=0.06):
    g = torch.Generator().manual_seed(seed)
    vol = torch.full(shape, FREE, dtype=torch.long)
    blobs = torch.rand(shape, generator=g) < density
    vol[blobs] = torch.randint(0, 17, (int(blobs.sum()),), generator=g)
    return vol


def test_sparseocc_ray_pattern():
    d = lidar_ray_directions()
    assert d.shape == (39 * 360, 3)  # 10 pitches atan-spaced + 29 continued up to 0.21 rad
    assert torch.allclose(d.norm(dim=1), torch.ones(len(d)))
    pitch = torch.asin(d[::360, 2])
    assert pitch[0].item() == pytest.approx(-math.pi / 4, abs=1e-6) and pitch[-1].item() > 0.21 > pitch[-2].item()


@pytest.mark.parametrize("origin_kind", ["corner", "edge", "inside"])
def test_first_hits_equal_sparseocc_kernel_on_edge_and_corner_rays(origin_kind):
    grid = VoxelGrid((-4.0, -4.0, -1.0), (4.0, 4.0, 2.2), (0.4, 0.4, 0.4))
    vol = _random_volume(grid.shape, seed=3)
    vol[:, :, 0] = 11  # ground
    origins = {"corner": [[0.0, 0.0, 0.6], [0.4, -0.8, 1.0]],  # on voxel corners
               "edge": [[0.2, 0.0, 0.6], [0.0, 0.2, 0.6]],  # on voxel edges
               "inside": [[0.13, -0.07, 0.71], [1.9, 1.3, 0.3]]}[origin_kind]
    origins = torch.tensor(origins, dtype=torch.float64)
    dirs = torch.cat([_edge_rays(), lidar_ray_directions(azimuth_step_deg=15.0)])
    vol[10:12, 10:12, 3:6] = FREE
    depth, (cls,) = first_hits([vol], grid, origins, dirs)
    assert depth.dtype == torch.float32
    k = 0
    hits = 0
    for o in origins.numpy():
        for d in dirs.numpy():
            ref_d, ref_c = _kernel_walk(vol.numpy(), grid.lower, 0.4, o, d)
            assert int(cls[k]) == ref_c, (o, d)
            if ref_c != FREE:
                hits += 1
                assert depth[0, k].item() == float(ref_d), (o, d)  # bit-equal float32
            else:
                assert math.isinf(depth[0, k].item())
            k += 1
    assert hits > k // 2


def test_a_zero_length_visit_at_an_edge_counts_and_depth_is_where_the_ray_leaves():
    # Voxel-unit grid; origin on the corner (2, 2, 1) of voxel (2, 2, 1); the ray runs at 45 degrees
    # in x-y through the vertical edge at (3, 3): the walk reaches (2, 3, 1) for zero length (y is
    # stepped before x on a tie), and that voxel counts.
    grid = VoxelGrid((0.0, 0.0, 0.0), (8.0, 8.0, 4.0), (1.0, 1.0, 1.0))
    vol = torch.full(grid.shape, FREE, dtype=torch.long)
    vol[2, 3, 1] = 4
    vol[5, 5, 1] = 9
    s = math.sqrt(0.5)
    depth, (cls,) = first_hits([vol], grid, torch.tensor([[2.0, 2.0, 1.0]], dtype=torch.float64),
                               torch.tensor([[s, s, 0.0]]))
    assert int(cls[0]) == 4
    assert depth[0, 0].item() == pytest.approx(math.sqrt(2.0), abs=1e-6)  # it leaves (2, 3, 1) at (3, 3)
    vol[2, 3, 1] = FREE  # the next voxel on the diagonal it leaves at (6, 6)
    depth, (cls,) = first_hits([vol], grid, torch.tensor([[2.0, 2.0, 1.0]], dtype=torch.float64),
                               torch.tensor([[s, s, 0.0]]))
    assert int(cls[0]) == 9 and depth[0, 0].item() == pytest.approx(4 * math.sqrt(2.0), abs=1e-5)


def test_origins_outside_the_grid_are_refused():
    grid = VoxelGrid((-4.0, -4.0, -1.0), (4.0, 4.0, 2.2), (0.4, 0.4, 0.4))
    vol = torch.full(grid.shape, FREE, dtype=torch.long)
    with pytest.raises(ValueError, match="inside the grid"):
        first_hits([vol], grid, torch.tensor([[0.0, 0.0, 3.0]]), lidar_ray_directions(90.0))


def _calc_rayiou(pairs):
    """SparseOcc's calc_rayiou over (pred (label, depth), gt (label, depth)) arrays, as written there."""
    thresholds = [1, 2, 4]
    gt_cnt, pred_cnt, tp_cnt = np.zeros(18), np.zeros(18), np.zeros((3, 18))
    for pcd_pred, pcd_gt in pairs:
        for j, threshold in enumerate(thresholds):
            tp_dist_mask = np.abs(pcd_pred[:, 1] - pcd_gt[:, 1]) < threshold
            for i in range(18):
                mp, mg = pcd_pred[:, 0] == i, pcd_gt[:, 0] == i
                if j == 0:
                    gt_cnt[i] += mg.sum()
                    pred_cnt[i] += mp.sum()
                tp_cnt[j][i] += (mg & mp & tp_dist_mask).sum()
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = [(tp_cnt[j] / (gt_cnt + pred_cnt - tp_cnt[j]))[:-1] for j in range(3)]
    return float(np.nanmean(iou)) * 100


def test_rayiou_equals_sparseocc_on_seeded_volumes():
    grid = VoxelGrid((-4.0, -4.0, -1.0), (4.0, 4.0, 2.2), (0.4, 0.4, 0.4))
    dirs = lidar_ray_directions(azimuth_step_deg=10.0)
    origins = torch.tensor([[0.0, 0.0, 0.6], [0.9, -0.4, 0.8]], dtype=torch.float64)
    m = RayIoU(grid)
    m.directions = dirs
    pairs = []
    for seed in range(3):
        gt = _random_volume(grid.shape, seed=10 + seed, density=0.05)
        gt[:, :, 0] = 11
        pred = gt.clone()
        flip = torch.rand(grid.shape, generator=torch.Generator().manual_seed(seed)) < 0.03
        pred[flip] = _random_volume(grid.shape, seed=20 + seed, density=1.0)[flip]
        pred = torch.roll(pred, shifts=seed % 2, dims=0)  # some depth errors of one voxel
        m.update(pred, gt, origins)
        ref = [[], []]
        for o in origins.numpy():
            for d in dirs.numpy():
                for j, v in enumerate((pred, gt)):
                    dd, c = _kernel_walk(v.numpy(), grid.lower, 0.4, o, d)
                    ref[j].append((c, dd))
        p, g = (np.array(r, dtype=np.float32) for r in ref)
        keep = g[:, 0].astype(int) != FREE
        pairs.append((p[keep], g[keep]))
    assert m.compute()["rayiou"] == pytest.approx(_calc_rayiou(pairs), abs=1e-9)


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
    # The wall moved 1.2 m further away: class right, depth off by >= 1 m on nearly every ray to it
    # (depth is where a ray leaves its first wall voxel; an oblique ray may leave the near voxel
    # through a side face, so under 1% of them err by less than 1 m).
    shifted = gt.clone()
    shifted[30:34, :, 1:] = FREE
    shifted[33:37, :, 1:] = 4
    m2 = RayIoU(grid, azimuth_step_deg=5.0)
    m2.update(shifted, gt, origins)
    r2 = m2.compute()
    assert r2["iou"]["1"]["car"] < 1.0 and r2["iou"]["4"]["car"] > 80.0  # only grazing rays err by >= 4 m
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
    assert len(o) == 7 and o.dtype == torch.float64 and torch.allclose(o[:, 2], torch.full((7,), 1.8, dtype=torch.float64))
    assert any(abs(float(x) - 0.9) < 1e-6 for x in o[:, 0])
    assert len(scene_lidar_origins(recs, 0, max_origins=2)) == 2
