"""Camera geometry stays float32 inside a bfloat16 autocast region ([train] precision = "bf16-mixed")."""
import torch

from radocc.data.cameras import nuscenes_rig
from radocc.ops import VoxelGrid
from radocc.ops.depth import project_points
from radocc.ops.grid import float32_geometry
from radocc.ops.voxel_pool import frustum_points, voxel_pool, voxel_pool_index, warp_volume

BF16 = dict(device_type="cpu", dtype=torch.bfloat16)


def test_float32_geometry_switches_autocast_off_inside_and_on_again_after():
    @float32_geometry
    def inside(a):
        return torch.is_autocast_enabled("cpu"), (a @ a).dtype

    a = torch.randn(4, 4)
    with torch.autocast(**BF16):
        assert (a @ a).dtype == torch.bfloat16
        assert inside(a) == (False, torch.float32)
        assert torch.is_autocast_enabled("cpu") and (a @ a).dtype == torch.bfloat16
    assert inside(a) == (False, torch.float32)  # outside autocast it changes nothing


def test_frustum_points_and_projections_are_the_float32_ones_under_bf16_autocast():
    K, T = nuscenes_rig(64, 176)
    aug = torch.eye(3).expand(1, 6, 3, 3).clone()
    aug[..., 0, 0] = 1.1  # a resize, so img_aug @ K is a real product
    args = (K[None], T[None], aug, torch.eye(4)[None], (8, 22), (64, 176), torch.arange(1.0, 45.0, 0.5))
    ref = frustum_points(*args)
    pts = torch.rand(500, 3) * 80 - 40
    uv_ref, z_ref = project_points(pts, K, T, aug[0])
    with torch.autocast(**BF16):
        got = frustum_points(*args)
        uv, z = project_points(pts, K, T, aug[0])
    assert got.dtype == torch.float32 and torch.equal(got, ref)
    assert torch.equal(uv, uv_ref) and torch.equal(z, z_ref)
    # what it guards against: the same einsum in bfloat16 puts 45 m points tens of centimetres off
    with torch.autocast(**BF16):
        bad = torch.einsum("nij,pj->npi", T[:, :3, :3], pts).float()
    assert (bad - torch.einsum("nij,pj->npi", T[:, :3, :3], pts)).abs().max() > 0.05


def test_voxel_pool_sums_bfloat16_features_in_float32():
    grid = VoxelGrid.from_shape((4, 4, 2), (-2.0, -2.0, -1.0), 1.0)
    g = torch.Generator().manual_seed(0)
    pts = torch.rand(1, 3000, 3, generator=g) * torch.tensor([4.0, 4.0, 2.0]) - torch.tensor([2.0, 2.0, 1.0])
    index, inside = voxel_pool_index(pts, grid)
    feats = (torch.rand(1, 3000, 3, generator=g) + 1.0).bfloat16()  # ~94 points a voxel
    vol = voxel_pool(feats, index, inside, 1, grid)
    ref = voxel_pool(feats.double(), index, inside, 1, grid)
    assert vol.dtype == torch.float32
    assert torch.allclose(vol.double(), ref, rtol=1e-6)
    # summed in bfloat16 the same voxels lose their low bits (8 bits of mantissa)
    lossy = feats.new_zeros(grid.num_voxels, 3).index_add(0, index[0], feats[0])
    assert (lossy.double() - ref[0].permute(1, 2, 3, 0).reshape(-1, 3)).abs().max() > 0.1


def test_warp_volume_samples_in_float32_and_returns_the_input_dtype():
    grid = VoxelGrid.from_shape((6, 5, 4), (-1.5, -1.0, -1.0), 0.5)
    vol = torch.randn(1, 3, 6, 5, 4)
    T = torch.eye(4)
    T[0, 3], T[1, 3] = 0.3, -0.2
    ref = warp_volume(vol, T[None], grid)
    with torch.autocast(**BF16):
        same = warp_volume(vol, T[None], grid)
        half = warp_volume(vol.bfloat16(), T[None], grid)
    assert torch.equal(same, ref)
    assert half.dtype == torch.bfloat16 and torch.allclose(half.float(), ref, atol=0.05)


def test_resize_images_keeps_the_pixel_transform_float32_under_bf16_autocast():
    """A teacher at another camera size (and a progressive-resizing step) resizes inside the bf16 forward; the
    rescaled img_aug must stay the float32 one, or the frustum's img_aug @ K mixes dtypes."""
    from radocc.ops.rays import resize_images

    images = torch.rand(1, 6, 3, 32, 88)
    aug = torch.eye(3).expand(1, 6, 3, 3).clone()
    aug[..., 0, 2] = 3.3
    ref_images, ref_aug = resize_images(images, aug, (16, 44))
    with torch.autocast(**BF16):
        got_images, got_aug = resize_images(images, aug, (16, 44))
        K, T = nuscenes_rig(16, 44)
        frustum_points(K[None], T[None], got_aug, torch.eye(4)[None], (2, 3), (16, 44), torch.arange(1.0, 10.0))
    assert got_aug.dtype == torch.float32 and torch.equal(got_aug, ref_aug)
    assert got_images.dtype == torch.float32 and torch.equal(got_images, ref_images)  # CPU autocast keeps upsampling float32
