
import pytest
import torch

from radocc.engine.tta import PAPER_VIEWS, TTAView, apply_view, predict_probs_tta, unflip
from radocc.ops import VoxelGrid
from radocc.ops.rays import generate_rays

GRID = VoxelGrid((-8.0, -8.0, -1.0), (8.0, 8.0, 3.0), (0.5, 0.5, 0.5))


def _batch(seed=0, h=16, w=24):
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]])
    cam2ego = torch.tensor([[0.0, 0, 1, 1.0], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]])  # looking along +x
    pts = torch.randn(200, 4, generator=g) * torch.tensor([4.0, 4.0, 0.5, 1.0])
    return {"images": torch.rand(1, 1, 3, h, w, generator=g), "K": K[None, None], "cam2ego": cam2ego[None, None],
            "img_aug": torch.eye(3)[None, None], "bda": torch.eye(4)[None], "points": [pts]}


def _splat_pixels(batch, depth=5.0):
    """A model that is exactly equivariant: each pixel's first channel splatted at 5 m along its ray,
    plus a LiDAR occupancy channel; logits (1, 2, X, Y, Z) in the (bda-augmented) ego frame."""
    h, w = batch["images"].shape[-2:]
    o, d = generate_rays(batch["K"], batch["cam2ego"], h, w, batch["img_aug"], batch["bda"])
    p = (o + depth * d).reshape(-1, 3)
    vi, inside = GRID.voxel_index(p)
    flat = GRID.flat_index(vi)[inside]
    val = batch["images"][0, 0, 0].reshape(-1)[inside]
    img = torch.zeros(GRID.num_voxels).index_add_(0, flat, val)
    pts = batch["points"][0][:, :3]
    pi, pin = GRID.voxel_index(pts)
    lid = torch.zeros(GRID.num_voxels).index_add_(0, GRID.flat_index(pi)[pin], torch.ones(int(pin.sum())))
    return torch.stack([img, lid]).view(1, 2, *GRID.shape) * 10


@pytest.mark.parametrize("view", [TTAView(image_flip=True), TTAView(flip_x=True), TTAView(flip_y=True),
                                  TTAView(image_flip=True, flip_x=True, flip_y=True)])
def test_flips_are_undone_exactly(view):
    b = _batch()
    ref = _splat_pixels(b)
    got = unflip(_splat_pixels(apply_view(b, view)), view)
    assert torch.allclose(got, ref, atol=1e-5)
    assert not torch.equal(apply_view(b, view)["images"], b["images"]) or not view.image_flip


def test_scaled_views_keep_the_geometry():
    # A zoomed view changes which pixels exist, not where they point: the splat's centre of mass stays.
    b = _batch()
    b["images"] = torch.ones_like(b["images"])
    ref = _splat_pixels(b)[0, 0]
    coords = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in GRID.shape], indexing="ij"), -1)
    com = lambda v: (v[..., None] * coords).sum((0, 1, 2)) / v.sum()
    for s in (0.96, 1.04):
        got = _splat_pixels(apply_view(b, TTAView(scale=s)))[0, 0]
        assert torch.allclose(com(got), com(ref), atol=0.15)
        assert (got.sum() / ref.sum()).item() == pytest.approx(1.0, abs=0.1)


def test_tta_averages_probabilities_and_leaves_the_batch_alone():
    b = _batch()
    before = b["images"].clone()
    probs = predict_probs_tta(_splat_pixels, b, PAPER_VIEWS, GRID)
    assert torch.equal(b["images"], before)
    assert torch.allclose(probs.sum(1), torch.ones(1, *GRID.shape))
    one = predict_probs_tta(_splat_pixels, b, (TTAView(),), GRID)
    assert torch.allclose(one, _splat_pixels(b).softmax(1))


def test_bev_flips_refuse_an_asymmetric_grid():
    grid = VoxelGrid((0.0, -8.0, -1.0), (16.0, 8.0, 3.0), (0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="symmetric"):
        predict_probs_tta(_splat_pixels, _batch(), PAPER_VIEWS, grid)
