import math

import pytest
import torch

from radocc.ops.depth import depth_bin_index, depth_map_from_points, patch_depth_bins, project_points
from radocc.ops.voxel_pool import frustum_points


def _cameras(n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[80.0, 0, 88.0], [0, 80.0, 32.0], [0, 0, 1]]).repeat(n, 1, 1).double()
    cam2ego = torch.eye(4).repeat(n, 1, 1).double()
    for i in range(n):
        yaw = 2 * math.pi * i / n
        # camera looks along ego +x rotated by yaw; camera axes x right, y down, z forward
        fwd = torch.tensor([math.cos(yaw), math.sin(yaw), 0.0])
        right = torch.tensor([math.sin(yaw), -math.cos(yaw), 0.0])
        down = torch.tensor([0.0, 0.0, -1.0])
        cam2ego[i, :3, :3] = torch.stack([right, down, fwd], 1).double()
        cam2ego[i, :3, 3] = torch.randn(3, generator=g).double() * 0.3
    img_aug = torch.eye(3).repeat(n, 1, 1).double()
    img_aug[:, 0, 0] = img_aug[:, 1, 1] = 0.9
    img_aug[:, 0, 2], img_aug[:, 1, 2] = -4.0, 2.0
    bda = torch.eye(4).double()
    bda[0, 0] = -1.0  # a flip of x, as BEV augmentation does
    return K, cam2ego, img_aug, bda


def test_projection_inverts_the_frustum():
    """A frustum point of feature pixel (i, j) at depth d projects back into that pixel's patch at z = d."""
    K, cam2ego, img_aug, bda = _cameras()
    depths = torch.tensor([2.0, 7.5, 30.0], dtype=torch.float64)
    H, W, h, w = 64, 176, 4, 11
    pts = frustum_points(K[None], cam2ego[None], img_aug[None], bda[None], (h, w), (H, W), depths)[0]  # (N, D, h, w, 3)
    for v in range(3):
        uv, z = project_points(pts[v].reshape(-1, 3), K, cam2ego, img_aug, bda)
        torch.testing.assert_close(z[v], depths[:, None, None].expand(3, h, w).reshape(-1))
        u = (torch.arange(w, dtype=torch.float64) + 0.5) * (W / w)
        vv = (torch.arange(h, dtype=torch.float64) + 0.5) * (H / h)
        torch.testing.assert_close(uv[v, :, 0], u.expand(3, h, w).reshape(-1))
        torch.testing.assert_close(uv[v, :, 1], vv[:, None].expand(3, h, w).reshape(-1))


def test_depth_map_keeps_the_nearest_point_per_patch():
    K, cam2ego, img_aug, bda = _cameras(n=1)
    H, W, h, w = 64, 176, 4, 11
    depths = torch.tensor([12.0, 5.0, 9.0], dtype=torch.float64)
    # three points on the ray of feature pixel (2, 7), one elsewhere, one behind the camera
    pts = frustum_points(K[None], cam2ego[None], img_aug[None], bda[None], (h, w), (H, W), depths)[0, 0]  # (D, h, w, 3)
    behind = frustum_points(K[None], cam2ego[None], img_aug[None], bda[None], (h, w), (H, W),
                            torch.tensor([-3.0], dtype=torch.float64))[0, 0, 0, 1, 1]
    cloud = torch.stack([pts[0, 2, 7], pts[1, 2, 7], pts[2, 2, 7], pts[2, 0, 0], behind])
    d = depth_map_from_points(cloud, K, cam2ego, img_aug, bda, (H, W), (h, w))
    assert d.shape == (1, h, w)
    expect = torch.zeros(1, h, w, dtype=torch.float64)
    expect[0, 2, 7], expect[0, 0, 0] = 5.0, 9.0
    torch.testing.assert_close(d, expect)


def test_depth_bins_follow_bevdet():
    d = torch.tensor([0.0, 0.99, 1.0, 1.49, 1.5, 44.49, 44.5, 60.0])
    k = depth_bin_index(d, 1.0, 45.0, 0.5)
    assert k.tolist() == [-1, -1, 0, 0, 1, 86, 87, -1]


def test_pixel_maps_keep_the_nearest_point_and_its_label():
    from radocc.ops.depth import pixel_maps_from_points

    K, cam2ego, img_aug, bda = _cameras(n=1)
    H, W = 8, 22
    depths = torch.tensor([12.0, 5.0, 9.0], dtype=torch.float64)
    pts = frustum_points(K[None], cam2ego[None], img_aug[None], bda[None], (H, W), (H, W), depths)[0, 0]  # (D, H, W, 3)
    cloud = torch.stack([pts[0, 3, 7], pts[1, 3, 7], pts[2, 3, 7], pts[2, 0, 0]])
    labels = torch.tensor([4, 11, 9, 15])
    d, c = pixel_maps_from_points(cloud, labels, K, cam2ego, img_aug, bda, (H, W))
    assert d.shape == c.shape == (1, H, W)
    assert d[0, 3, 7].item() == pytest.approx(5.0) and c[0, 3, 7].item() == 11  # the nearest point's label
    assert d[0, 0, 0].item() == pytest.approx(9.0) and c[0, 0, 0].item() == 15
    assert int((d > 0).sum()) == 2 and int((c > 0).sum()) == 2
    # the depth map at full resolution is the same function
    torch.testing.assert_close(d, depth_map_from_points(cloud, K, cam2ego, img_aug, bda, (H, W), (H, W)))
    # on 2 x 2 patches: the nearest of the points in a patch, and its label
    d2, c2 = pixel_maps_from_points(cloud, labels, K, cam2ego, img_aug, bda, (H, W), feat_hw=(4, 11))
    assert d2.shape == (1, 4, 11) and d2[0, 1, 3].item() == pytest.approx(5.0) and c2[0, 1, 3].item() == 11
    torch.testing.assert_close(d2, depth_map_from_points(cloud, K, cam2ego, img_aug, bda, (H, W), (4, 11)))


def test_patch_depth_bins_take_the_nearest_surface_of_each_patch():
    inf = float("inf")
    depth = torch.tensor([[[10.0, 3.2, inf, inf],
                           [0.0, 7.0, inf, 50.0],
                           [0.4, 0.0, 44.9, 12.0],
                           [inf, 0.9, 45.0, 30.0]]])  # 0 = outside the image, inf = sky
    bins = patch_depth_bins(depth, (2, 2), 1.0, 45.0, 0.5)
    # patch (0, 0): 3.2 m is the nearest surface -> bin floor((3.2 - 1) / 0.5) = 4; (0, 1): sky and 50 m, beyond the
    # bins -> none; (1, 0): 0.4 and 0.9 m lie before the first bin, 0 is outside -> none; (1, 1): 12 m -> bin 22
    assert bins.tolist() == [[[4, -1], [-1, 22]]]
    # a map that does not tile into the feature pixels is refused (4 rows in patches of 2 cannot make 3)
    with pytest.raises(ValueError, match="does not tile"):
        patch_depth_bins(torch.ones(1, 4, 4), (3, 2), 1.0, 45.0, 0.5)
    # the last patch may be cut by the edge, as the backbone rounds the feature size up
    assert patch_depth_bins(torch.full((1, 5, 4), 2.0), (2, 2), 1.0, 45.0, 0.5).tolist() == [[[2, 2], [2, 2]]]
