"""voxel_pool_outer (the LSS pooling without forming the depth x context product) against its reference,
voxel_pool of the formed product: equal values and gradients, float64 gradcheck, duplicate voxels and points
outside the grid, bfloat16 inputs; and the student's lift, which takes it, against the formed path."""
import dataclasses

import pytest
import torch

from radocc.ops.grid import VoxelGrid
from radocc.ops.voxel_pool import voxel_pool, voxel_pool_outer


def _case(b=2, n=2, d=5, h=3, w=4, c=3, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    grid = VoxelGrid((0.0, 0.0, 0.0), (2.0, 2.0, 1.0), (1.0, 1.0, 1.0))  # 4 voxels: many points share one
    depth = torch.rand(b, n, d, h, w, generator=g, dtype=dtype).softmax(2).requires_grad_()
    context = torch.randn(b, n, c, h, w, generator=g, dtype=dtype).requires_grad_()
    local = torch.randint(0, grid.num_voxels, (b, n, d, h, w), generator=g)
    index = local + torch.arange(b).view(b, 1, 1, 1, 1) * grid.num_voxels
    inside = torch.rand(b, n, d, h, w, generator=g) < 0.6  # the rest fall outside
    return grid, depth, context, index, inside


def _reference(depth, context, index, inside, b, grid):
    lifted = (depth[:, :, :, None] * context[:, :, None]).permute(0, 1, 2, 4, 5, 3)  # (B, N, D, h, w, C)
    return voxel_pool(lifted, index, inside, b, grid)


def test_voxel_pool_outer_equals_the_formed_product_and_its_gradient():
    grid, depth, context, index, inside = _case()
    out = voxel_pool_outer(depth, context, index, inside, 2, grid)
    ref = _reference(depth, context, index, inside, 2, grid)
    assert out.shape == (2, 3, 2, 2, 1)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    w = torch.randn_like(ref)
    ga = torch.autograd.grad((out * w).sum(), (depth, context))
    gb = torch.autograd.grad((ref * w).sum(), (depth, context))
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    # by hand: voxel 0 of batch 0, channel 0 is the sum of depth x context over the points inside it
    sel = (index[0] == 0) & inside[0]
    hand = sum(float(depth[0, i, k, y, x].detach() * context[0, i, 0, y, x].detach()) for i, k, y, x in sel.nonzero().tolist())
    assert abs(float(out[0, 0, 0, 0, 0].detach()) - hand) < 1e-12


def test_voxel_pool_outer_gradcheck():
    grid, depth, context, index, inside = _case(b=1, n=1, d=3, h=2, w=2, c=2, seed=1)
    assert torch.autograd.gradcheck(lambda dd, cc: voxel_pool_outer(dd, cc, index, inside, 1, grid), (depth, context))


def test_voxel_pool_outer_bfloat16_sums_in_float32_and_bad_shapes_are_refused():
    grid, depth, context, index, inside = _case(dtype=torch.float32)
    out = voxel_pool_outer(depth.bfloat16(), context.bfloat16(), index, inside, 2, grid)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out, _reference(depth.bfloat16().float(), context.bfloat16().float(), index, inside, 2, grid))
    with pytest.raises(ValueError, match="do not match"):
        voxel_pool_outer(depth, context[:, :, :, :2], index, inside, 2, grid)


def test_the_students_lift_pools_as_the_formed_path():
    from radocc.data.cameras import nuscenes_rig
    from radocc.models import build_student, load_config
    from radocc.ops.voxel_pool import frustum_points, voxel_pool_index

    cfg = load_config("tiny")
    torch.manual_seed(0)
    student = build_student(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, backbone="resnet18"))).double()
    view = student.view
    h, w = cfg.student.image_size
    K, T = nuscenes_rig(h, w)
    K, T = K[None].double(), T[None].double()
    aug, bda = torch.eye(3, dtype=torch.float64).expand(1, 6, 3, 3).clone(), torch.eye(4, dtype=torch.float64)[None]
    feats = student.features(torch.randn(1, 6, 3, h, w, dtype=torch.float64)).detach().requires_grad_()
    vol, depth = view(feats, K, T, aug, bda, (h, w))
    fh, fw = feats.shape[-2:]
    pts = frustum_points(K, T, aug, bda, (fh, fw), (h, w), view.depths.double())
    index, inside = voxel_pool_index(pts, student.grid)
    d2, lifted = view.lift(feats.flatten(0, 1))
    ref = voxel_pool(lifted.reshape(1, 6, len(view.depths), fh, fw, -1), index, inside, 1, student.grid)
    assert int(inside.sum()) > 0
    torch.testing.assert_close(vol, ref, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(depth.flatten(0, 1), d2)
    wgt = torch.randn_like(ref)
    ga = torch.autograd.grad((vol * wgt).sum(), feats)[0]
    gb = torch.autograd.grad((ref * wgt).sum(), feats)[0]
    torch.testing.assert_close(ga, gb, rtol=1e-9, atol=1e-12)
