"""radocc.ops.stereo: the plane-sweep geometry against hand-built cases, the cost's gradients."""
import math

import torch

from radocc.data.cameras import camera_to_ego, nuscenes_rig
from radocc.ops.stereo import plane_sweep_cost, plane_sweep_grid

DEPTHS = torch.arange(1.0, 45.0, 0.5)


def _rig(b=1, h=96, w=264):
    K, T = nuscenes_rig(h, w)
    return K[None].repeat(b, 1, 1, 1), T[None].repeat(b, 1, 1, 1)


def test_zero_motion_lands_every_depth_on_its_own_pixel_under_any_image_augmentation():
    """Without motion every hypothesis of a pixel projects back onto that pixel's centre, whatever the
    image augmentation (scale, shift, flip, rotation) and BEV flip, and the cost of features with
    themselves is 1 at every depth."""
    K, T = _rig()
    g = torch.Generator().manual_seed(0)
    A = torch.eye(3).repeat(1, 6, 1, 1)
    A[..., 0, 0] = A[..., 1, 1] = 1.05
    A[..., 0, 2] = -3.0
    A[0, 1] = torch.tensor([[-1.0, 0.0, 264.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ A[0, 1]
    r = math.radians(4.0)
    A[0, 2] = torch.tensor([[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]]) @ A[0, 2]
    bda = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))[None]
    grid, valid = plane_sweep_grid(K, T, A, bda, torch.eye(4)[None], (12, 33), (96, 264), DEPTHS)
    assert grid.shape == (1, 6, len(DEPTHS), 12, 33, 2) and valid.all()
    u = (torch.arange(33) + 0.5) / 33 * 2 - 1
    v = (torch.arange(12) + 0.5) / 12 * 2 - 1
    assert torch.allclose(grid[..., 0], u.expand_as(grid[..., 0]), atol=1e-4)
    assert torch.allclose(grid[..., 1], v[:, None].expand_as(grid[..., 1]), atol=1e-4)
    f = torch.randn(6, 8, 12, 33, generator=g)
    cost = plane_sweep_cost(f, f, grid[0], valid[0])
    assert torch.allclose(cost, torch.ones_like(cost), atol=1e-4)


def test_a_bev_flip_with_its_conjugated_pose_is_the_same_matching():
    """The data set expresses the current frame and the pose in the BEV-flipped ego frame
    (``bda @ pose @ bda^-1``); the hypotheses must land on the same previous pixels as unflipped."""
    K, T = _rig()
    A = torch.eye(3).repeat(1, 6, 1, 1)
    P = torch.eye(4)
    P[:3, 3] = torch.tensor([-2.7, 0.3, 0.0])
    c, s = math.cos(0.05), math.sin(0.05)
    P[:2, :2] = torch.tensor([[c, -s], [s, c]])
    ref, vref = plane_sweep_grid(K, T, A, torch.eye(4)[None], P[None], (12, 33), (96, 264), DEPTHS)
    for flip in ([-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]):
        F = torch.diag(torch.tensor(flip + [1.0, 1.0]))
        got, vgot = plane_sweep_grid(K, T, A, F[None], (F @ P @ F)[None], (12, 33), (96, 264), DEPTHS)
        assert torch.allclose(got, ref, atol=1e-4) and torch.equal(vgot, vref)


def _wall_features(cam2ego, K, cur_from_frame, hw, image_hw, wall_y, freqs):
    """Features of a textured wall (the plane ego y = wall_y of the current frame) as one camera sees
    it: at each feature pixel, cos / sin of the wall point's (x, z) in the current ego frame."""
    h, w = hw
    H, W = image_hw
    v, u = torch.meshgrid((torch.arange(h) + 0.5) * H / h, (torch.arange(w) + 0.5) * W / w, indexing="ij")
    rays_cam = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(K).T  # (h, w, 3)
    M = cur_from_frame @ cam2ego
    o = M[:3, 3]
    d = rays_cam @ M[:3, :3].T
    t = (wall_y - o[1]) / d[..., 1]
    p = o + t[..., None] * d  # (h, w, 3) on the wall, current ego
    phase = p[..., 0:1] * freqs[:, 0] + p[..., 2:3] * freqs[:, 1]
    return torch.cat([phase.cos(), phase.sin()], -1).permute(2, 0, 1)  # (2F, h, w)


def test_a_textured_wall_seen_from_a_moving_car_matches_best_at_its_depth():
    """A side camera (looking left, 1.5 m up) passes a textured wall 10.25 m to its left; the car drove
    2.7 m forward since the previous keyframe. At nearly every pixel that sees the wall in both frames, the
    best-matching bin is the wall's depth (10.0-10.5 m): the sweep's direction, pose convention and
    projection are right. Without motion the cost would be flat (the previous test)."""
    h, w, H, W = 48, 132, 96, 264
    K = torch.tensor([[209.0, 0.0, 132.0], [0.0, 209.0, 48.0], [0.0, 0.0, 1.0]])
    T = camera_to_ego((0.0, 0.0, 1.5), 90.0)
    cur_from_prev = torch.eye(4)
    cur_from_prev[0, 3] = -2.7  # the previous ego origin lies 2.7 m behind the current one
    freqs = torch.tensor([[2.1, 0.3], [0.9, 1.7], [3.3, -0.8], [1.4, 2.6], [0.5, -2.2], [2.7, 1.1]])
    cur = _wall_features(T, K, torch.eye(4), (h, w), (H, W), 10.25, freqs)
    prev = _wall_features(T, K, cur_from_prev, (h, w), (H, W), 10.25, freqs)
    depths = torch.arange(1.0, 45.0, 0.5)
    grid, valid = plane_sweep_grid(K[None, None], T[None, None], torch.eye(3)[None, None], torch.eye(4)[None],
                                   cur_from_prev[None], (h, w), (H, W), depths)
    cost = plane_sweep_cost(cur[None], prev[None], grid[0], valid[0])[0]  # (D, h, w)
    true_bin = int(((10.25 - 1.0) / 0.5))
    seen = valid[0, 0, true_bin]
    assert seen.float().mean() > 0.5
    best = cost.argmax(0)
    assert ((best - true_bin).abs() <= 1)[seen].float().mean() > 0.95
    assert (cost[true_bin][seen] > 0.95).float().mean() > 0.95


def test_the_cost_is_differentiable_in_both_frames_features_float64():
    K, T = _rig(h=16, w=24)
    P = torch.eye(4)
    P[0, 3] = -1.0
    depths = torch.tensor([2.0, 4.0, 8.0])
    grid, valid = plane_sweep_grid(K.double(), T.double(), torch.eye(3, dtype=torch.float64).repeat(1, 6, 1, 1),
                                   torch.eye(4, dtype=torch.float64)[None], P.double()[None], (4, 6), (16, 24), depths.double())
    assert valid.any() and not valid.all()
    g = torch.Generator().manual_seed(1)
    cur = torch.randn(6, 3, 4, 6, generator=g, dtype=torch.float64, requires_grad=True)
    prev = torch.randn(6, 3, 4, 6, generator=g, dtype=torch.float64, requires_grad=True)
    # grid points exactly on a pixel centre make bilinear sampling non-differentiable: nudge them off
    grid = grid[0] + 1e-3
    assert torch.autograd.gradcheck(lambda a, b: plane_sweep_cost(a, b, grid, valid[0]), (cur, prev))
    out = plane_sweep_cost(cur, prev, grid, valid[0])
    assert (out[~valid[0]] == 0).all()
