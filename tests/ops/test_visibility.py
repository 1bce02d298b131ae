"""radocc.ops.visibility: the voxels a set of cameras sees, against a hand-derived field of view."""
import pytest
import torch

from radocc.ops.grid import VoxelGrid
from radocc.ops.visibility import voxels_in_view

GRID = VoxelGrid(lower=(-4.0, -4.0, -2.0), upper=(4.0, 4.0, 2.0), voxel_size=(1.0, 1.0, 1.0))
H, W = 8, 16


def _camera(forward: int = 1):
    """A pinhole at the ego origin looking along ego +x (forward = 1) or -x (-1); f = 10, centre (8, 4)."""
    K = torch.tensor([[10.0, 0, 8.0], [0, 10.0, 4.0], [0, 0, 1]])
    c2e = torch.eye(4)
    # camera axes in the ego frame: x right, y down, z forward
    c2e[:3, :3] = torch.tensor([[0.0, 0, forward], [-forward, 0, 0], [0, -1, 0]])
    return K, c2e


def _batch(*forwards, img_aug=None):
    cams = [_camera(f) for f in forwards]
    K = torch.stack([k for k, _ in cams])[None]
    c2e = torch.stack([c for _, c in cams])[None]
    aug = torch.eye(3).repeat(1, len(cams), 1, 1) if img_aug is None else img_aug.repeat(1, len(cams), 1, 1)
    return K, c2e, aug


def _by_hand():
    """Seen by the +x camera: x > 0, -0.8 x <= y < 0.8 x (u = 8 - 10 y / x in [0, 16)) and
    -0.4 x < z <= 0.4 x (v = 4 - 10 z / x in [0, 8))."""
    c = GRID.centers()
    x, y, z = c[..., 0], c[..., 1], c[..., 2]
    return (x > 0) & (-0.8 * x < y) & (y <= 0.8 * x) & (-0.4 * x < z) & (z <= 0.4 * x)


def test_one_camera_sees_its_field_of_view():
    K, c2e, aug = _batch(1)
    seen = voxels_in_view(GRID, K, c2e, aug, None, (H, W))
    assert seen.shape == (1, 8, 8, 4) and seen.dtype == torch.bool
    torch.testing.assert_close(seen[0], _by_hand())
    ix = lambda p: tuple(int(v) for v in GRID.voxel_index(torch.tensor([p]))[0][0])  # noqa: E731
    assert seen[0][ix((3.5, 0.5, 0.5))] and seen[0][ix((3.5, 2.5, 0.5))]
    assert not seen[0][ix((-3.5, 0.5, 0.5))]  # behind
    assert not seen[0][ix((0.5, 3.5, 0.5))]   # outside the horizontal field
    assert not seen[0][ix((3.5, 2.5, 1.5))]   # above it: z 1.5 > 0.4 x = 1.4
    # x = 1.5 / 2.5 / 3.5: 2 heights (z = +-0.5) x 2 / 4 / 6 columns (|y| < 1.2 / 2.0 / 2.8); x = 0.5 sees none
    assert int(seen.sum()) == int(_by_hand().sum()) == 24


def test_cameras_are_a_union_and_a_flip_of_the_image_sees_the_same():
    K, c2e, aug = _batch(1, -1)
    both = voxels_in_view(GRID, K, c2e, aug, None, (H, W))[0]
    front = voxels_in_view(GRID, K[:, :1], c2e[:, :1], aug[:, :1], None, (H, W))[0]
    back = voxels_in_view(GRID, K[:, 1:], c2e[:, 1:], aug[:, 1:], None, (H, W))[0]
    torch.testing.assert_close(both, front | back)
    torch.testing.assert_close(back, front.flip(0).flip(1))  # the -x camera: the +x one turned by 180 degrees
    assert not (front & back).any()
    mirror = torch.tensor([[-1.0, 0, W], [0, 1, 0], [0, 0, 1]])
    K, c2e, aug = _batch(1, img_aug=mirror)
    torch.testing.assert_close(voxels_in_view(GRID, K, c2e, aug, None, (H, W))[0], front)


def test_bev_flip_flips_the_mask_and_min_depth_drops_near_voxels():
    K, c2e, aug = _batch(1)
    bda = torch.eye(4)
    bda[0, 0] = -1.0  # the labels and the voxel grid flipped in x, as BEV augmentation does
    flipped = voxels_in_view(GRID, K, c2e, aug, bda[None], (H, W))[0]
    torch.testing.assert_close(flipped, _by_hand().flip(0))
    far = voxels_in_view(GRID, K, c2e, aug, None, (H, W), min_depth=2.0)[0]
    torch.testing.assert_close(far, _by_hand() & (GRID.centers()[..., 0] > 2.0))


def test_refuses_unbatched_cameras():
    K, c2e, aug = _batch(1)
    with pytest.raises(ValueError, match=r"\(B, N, \.\.\.\)"):
        voxels_in_view(GRID, K[0], c2e[0], aug[0], None, (H, W))
