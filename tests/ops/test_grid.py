import pytest
import torch

from radocc.ops import VoxelGrid


def test_occ3d_default_shape_and_centres():
    g = VoxelGrid.occ3d()
    assert g.shape == (200, 200, 16)
    c = g.centers()
    # DESIGN.md: centre of (i, j, k) = (-40 + 0.4 (i + 0.5), -40 + 0.4 (j + 0.5), -1 + 0.4 (k + 0.5))
    assert torch.allclose(c[0, 0, 0], torch.tensor([-39.8, -39.8, -0.8]))
    assert torch.allclose(c[199, 199, 15], torch.tensor([39.8, 39.8, 5.2]))
    assert torch.allclose(c[100, 50, 3], torch.tensor([0.2, -19.8, 0.4]), atol=1e-5)


def test_voxel_index_is_floor_of_metres():
    g = VoxelGrid.occ3d()
    pts = torch.tensor([[-40.0, -40.0, -1.0], [0.0, 0.0, 0.0], [39.99, -0.01, 5.39], [40.0, 0.0, 0.0]])
    idx, inside = g.voxel_index(pts)
    assert idx.tolist()[:3] == [[0, 0, 0], [100, 100, 2], [199, 99, 15]]
    assert inside.tolist() == [True, True, True, False]
    assert g.flat_index(torch.tensor([1, 2, 3])) == (1 * 200 + 2) * 16 + 3


def test_any_range_and_voxel_size():
    g = VoxelGrid((-20.0, -20.0, -1.0), (20.0, 20.0, 5.4), (0.4, 0.4, 0.8))
    assert g.shape == (100, 100, 8)
    assert VoxelGrid.from_shape((4, 5, 6), (0, 0, 0), 0.5).upper == (2.0, 2.5, 3.0)


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        (dict(lower=(0, 0, 0), upper=(1, 1, 1), voxel_size=(0.3, 0.5, 0.5)), "whole number"),
        (dict(lower=(0, 0, 0), upper=(1, -1, 1), voxel_size=(0.5, 0.5, 0.5)), "must exceed"),
        (dict(lower=(0, 0, 0), upper=(1, 1, 1), voxel_size=(0.5, 0.0, 0.5)), "positive"),
        (dict(lower=(0, 0), upper=(1, 1, 1), voxel_size=(0.5, 0.5, 0.5)), "3 entries"),
    ],
)
def test_bad_grid_is_refused(kwargs, msg):
    with pytest.raises(ValueError, match=msg):
        VoxelGrid(**kwargs)
