import math

import pytest
import torch

from radocc.data.cameras import camera_to_ego, nuscenes_rig
from radocc.ops import (VoxelGrid, generate_rays, ray_aabb_intersect, rays_from_pixels, resize_images, sample_pixels,
                        scale_image_grid)


def _project(points_ego, K, cam2ego):
    """ego points (P, 3) -> original-image pixels (P, 2) and camera depth (P,)."""
    ego2cam = torch.linalg.inv(cam2ego)
    pc = points_ego @ ego2cam[:3, :3].T + ego2cam[:3, 3]
    uv = pc @ K.T
    return uv[:, :2] / uv[:, 2:], pc[:, 2]


def _img_aug(scale, rot_deg, flip, crop, width):
    """BEVDet-style augmentation as one 3x3 matrix: resize, crop, flip, rotate about the centre."""
    A = torch.diag(torch.tensor([scale, scale, 1.0], dtype=torch.float64))
    A[0, 2], A[1, 2] = -crop[0], -crop[1]
    if flip:
        A = torch.tensor([[-1.0, 0, width], [0, 1, 0], [0, 0, 1]], dtype=torch.float64) @ A
    r = math.radians(rot_deg)
    c = torch.tensor([width / 2, 100.0])
    R = torch.tensor([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]], dtype=torch.float64)
    T1 = torch.eye(3, dtype=torch.float64)
    T1[:2, 2] = -c
    T2 = torch.eye(3, dtype=torch.float64)
    T2[:2, 2] = c
    return (T2 @ R @ T1 @ A).float()


def test_pixel_centre_ray_of_the_principal_point_is_the_optical_axis():
    K, T = nuscenes_rig(384, 704)
    o, d = generate_rays(K[None], T[None], 384, 704)
    # the principal point (352, 192) is a pixel corner; the mean of the 4 centres around it is the axis
    axis = d[0, :, 191:193, 351:353].mean(dim=(1, 2))
    axis = torch.nn.functional.normalize(axis, dim=-1)
    assert torch.allclose(axis, T[:, :3, 2], atol=1e-6)
    assert torch.allclose(o[0, :, 0, 0], T[:, :3, 3])
    assert torch.allclose(d.norm(dim=-1), torch.ones(()), atol=1e-6)


@pytest.mark.parametrize("flip", [False, True])
def test_ray_through_augmented_pixel_passes_through_the_point(flip):
    torch.manual_seed(0)
    K, T = nuscenes_rig(384, 704)
    K, T = K[1], T[1]  # CAM_FRONT_RIGHT
    A = _img_aug(1.07, 4.0, flip, (10.0, 30.0), 704)
    # points in front of the camera
    pc = torch.stack([torch.rand(50) * 8 - 4, torch.rand(50) * 4 - 2, torch.rand(50) * 30 + 2], dim=1)
    pts = pc @ T[:3, :3].T + T[:3, 3]
    uv, z = _project(pts, K, T)
    uv_aug = (torch.cat([uv, torch.ones(50, 1)], 1) @ A.T)[:, :2]
    bda = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))  # flip x
    rays = rays_from_pixels(torch.zeros(50, dtype=torch.long), torch.zeros(50, dtype=torch.long), uv_aug,
                            K[None, None], T[None, None], A[None, None], bda[None])
    target = pts @ bda[:3, :3].T
    t = ((target - rays.origins) * rays.directions).sum(-1)
    closest = rays.origins + t[:, None] * rays.directions
    assert (closest - target).norm(dim=-1).max() < 1e-3
    assert torch.allclose(t, (pts - T[:3, 3]).norm(dim=-1), atol=1e-3)


@pytest.mark.parametrize("scale", [0.25, 0.5])
def test_a_coarse_render_grid_sees_what_its_pixel_centres_cover_in_the_image(scale):
    # the ray of grid pixel (u', v') is the image's ray at ((u' + 0.5) W / W', (v' + 0.5) H / H'), with
    # the image's own augmentation (resize, crop, flip, rotation) and a BEV flip
    K, T = nuscenes_rig(96, 264)
    A = _img_aug(1.07, 4.0, True, (10.0, 6.0), 264)[None, None].expand(1, 6, 3, 3)
    bda = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))[None]
    Ag, (hg, wg) = scale_image_grid(A, (96, 264), scale)
    assert (hg, wg) == (round(96 * scale), round(264 * scale)) and Ag.shape == A.shape
    b, v, pix = sample_pixels(hg * wg * 6, 1, 6, hg, wg)  # every grid pixel of every camera
    coarse = rays_from_pixels(b, v, pix, K[None], T[None], Ag, bda)
    fine = rays_from_pixels(b, v, pix * torch.tensor([264 / wg, 96 / hg]), K[None], T[None], A, bda)
    assert torch.allclose(coarse.directions, fine.directions, atol=1e-6)
    assert torch.allclose(coarse.origins, fine.origins)
    # identity at scale 1; out of (0, 1] refused; no img_aug needs the batch shape
    assert scale_image_grid(A, (96, 264), 1.0) == (A, (96, 264))
    none, hw = scale_image_grid(None, (96, 264), scale, batch_shape=(1, 6))
    assert hw == (hg, wg)
    assert torch.allclose(none, torch.diag(torch.tensor([wg / 264, hg / 96, 1.0])).expand(1, 6, 3, 3))
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match=r"render scale must be in \(0, 1\]"):
            scale_image_grid(A, (96, 264), bad)


def test_resized_images_average_each_block_and_their_pixels_see_the_same_points():
    # a 2x reduction averages each 2 x 2 block (what loading the image at half size gives); a point of
    # the world lands in the resized image at its old pixel coordinates x (W'/W, H'/H)
    g = torch.Generator().manual_seed(0)
    img = torch.rand(2, 6, 3, 8, 12, generator=g, dtype=torch.float64)
    K, T = nuscenes_rig(8, 12)
    A = _img_aug(1.07, 4.0, True, (1.0, 0.5), 12)[None, None].expand(2, 6, 3, 3)
    small, As = resize_images(img, A, (4, 6))
    assert small.shape == (2, 6, 3, 4, 6) and As.shape == A.shape
    blocks = img.reshape(2, 6, 3, 4, 2, 6, 2).mean((-3, -1))
    assert torch.allclose(small, blocks)
    pts = torch.tensor([[10.0, 1.0, 0.5], [6.0, -2.0, 1.2]], dtype=torch.float64)
    uv, _ = _project(pts, (A[0, 0].double() @ K[0].double()), T[0].double())
    uv_small, _ = _project(pts, (As[0, 0].double() @ K[0].double()), T[0].double())
    assert torch.allclose(uv_small, uv * 0.5)
    # any size (not a multiple) is bilinear at the new pixel centres; no img_aug is the identity's
    odd, Ai = resize_images(img[0], None, (5, 7))
    assert odd.shape == (6, 3, 5, 7) and torch.allclose(Ai, torch.diag(torch.tensor([7 / 12, 5 / 8, 1.0])).double())
    # the same size passes the very tensors; a bad size or a tensor without (C, H, W) is refused
    same, A2 = resize_images(img, A, (8, 12))
    assert same is img and A2 is A
    for bad in ((0, 6), (4, -1)):
        with pytest.raises(ValueError, match="positive"):
            resize_images(img, A, bad)
    with pytest.raises(ValueError, match=r"\(\.\.\., C, H, W\)"):
        resize_images(torch.rand(8, 12), None, (4, 6))


def test_resized_images_are_those_the_data_pipeline_loads_at_that_size():
    # the teacher at 96 x 264 beside a 192 x 528 student: resizing the student's (eval) images equals
    # warping the original image straight to the teacher's size, as its own data pipeline would
    from radocc.data.augment import sample_image_aug, warp_image

    g = torch.Generator().manual_seed(1)
    raw = torch.rand(3, 24, 66, generator=g)
    big = torch.from_numpy(sample_image_aug(None, (24, 66), (12, 66))).float()  # width kept, bottom crop
    small_direct = torch.from_numpy(sample_image_aug(None, (24, 66), (6, 33))).float()
    hi = warp_image(raw, big, (12, 66))
    lo, A = resize_images(hi[None], big[None], (6, 33))
    assert torch.allclose(A[0], small_direct, atol=1e-6)
    assert torch.allclose(lo[0], warp_image(raw, small_direct, (6, 33)), atol=1e-6)


def test_sample_pixels_count_distinct_and_mask():
    g = torch.Generator().manual_seed(0)
    b, v, pix = sample_pixels(1000, 2, 6, 20, 30, generator=g)
    assert b.shape == (1000,) and pix.shape == (1000, 2)
    key = ((b * 6 + v) * 20 + (pix[:, 1] - 0.5).long()) * 30 + (pix[:, 0] - 0.5).long()
    assert key.unique().numel() == 1000
    assert (pix - 0.5 == (pix - 0.5).round()).all()
    assert set(b.tolist()) == {0, 1} and set(v.tolist()) == set(range(6))
    mask = torch.zeros(2, 6, 20, 30, dtype=torch.bool)
    mask[1, 3, 5:8, 10:12] = True
    b, v, pix = sample_pixels(100, 2, 6, 20, 30, mask=mask, generator=g)
    assert len(b) == 6  # fewer allowed pixels than asked: all of them
    assert (b == 1).all() and (v == 3).all()
    assert mask[b, v, (pix[:, 1] - 0.5).long(), (pix[:, 0] - 0.5).long()].all()
    with pytest.raises(ValueError, match="mask must be"):
        sample_pixels(10, 2, 6, 20, 30, mask=mask[0])


def test_ray_aabb_intersect():
    grid = VoxelGrid.from_shape((10, 10, 10), (0, 0, 0), 1.0)
    o = torch.tensor([[-1.0, 5, 5], [5, 5, 5], [5, 5, 5], [-1, -1, 5], [5, 5, 5]])
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0, 0], [0, 0, 1], [1, 1, 0], [-1, 0, 0], [0, -1, 0]]), dim=-1)
    t0, t1, hit = ray_aabb_intersect(o, d, grid)
    assert hit.tolist() == [True, True, True, False, True]
    assert torch.allclose(t0[:3], torch.tensor([1.0, 0, 0]))
    assert torch.allclose(t1[:3], torch.tensor([11.0, 5, 5 * math.sqrt(2)]))


def test_singular_or_misshapen_camera_is_refused():
    K, T = nuscenes_rig(384, 704)
    bad = K.clone()
    bad[0, 2, 2] = 0.0
    bad[0, 0, 0] = 0.0
    with pytest.raises(ValueError, match="K is singular"):
        generate_rays(bad[None], T[None], 4, 4)
    with pytest.raises(ValueError, match="cam2ego must be"):
        generate_rays(K[None], T[None, :, :3], 4, 4)
    nan = K.clone()
    nan[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        generate_rays(nan[None], T[None], 4, 4)


def test_camera_to_ego_is_a_rotation():
    m = camera_to_ego((1.0, 2.0, 1.5), 37.0, 5.0)
    r = m[:3, :3]
    assert torch.allclose(r @ r.T, torch.eye(3), atol=1e-6)
    assert torch.isclose(torch.linalg.det(r), torch.tensor(1.0))


def test_depth_scale_turns_distance_along_the_ray_into_camera_z_depth():
    from radocc.ops import ray_depth_scale

    K, cam2ego = nuscenes_rig(64, 176)
    K, cam2ego = K[None].double(), cam2ego[None].double()
    bda = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))[None]  # a BEV flip of x
    aug = _img_aug(1.05, 4.0, True, (3.0, 2.0), 176)[None, None].expand(1, 6, 3, 3).double()
    b, v, pix = sample_pixels(64, 1, 6, 64, 176, generator=torch.Generator().manual_seed(1))
    rays = rays_from_pixels(b, v, pix, K, cam2ego, aug, bda)
    scale = ray_depth_scale(rays, cam2ego, bda)
    t = 7.0
    p = rays.origins + t * rays.directions  # a point 7 m along each ray, in the BEV-augmented ego frame
    p_ego = p @ torch.linalg.inv(bda[0, :3, :3]).T  # undo the flip
    for i in range(len(rays)):
        _, z = _project(p_ego[i : i + 1], K[0, v[i]], cam2ego[0, v[i]])
        assert (t / scale[i]).item() == pytest.approx(z.item(), rel=1e-6)  # z-depth = distance / scale (float32 rig)
    assert bool((scale >= 1.0).all())
