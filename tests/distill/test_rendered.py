import pytest
import torch

from radocc.data.cameras import nuscenes_rig
from radocc.distill import RenderedDistillation
from radocc.ops import VoxelGrid

GRID = VoxelGrid((-10.0, -10.0, -1.0), (10.0, 10.0, 3.0), (0.5, 0.5, 0.5))
H, W = 24, 44


def _batch(b=2):
    K, T = nuscenes_rig(H, W)
    K, T = K[None].repeat(b, 1, 1, 1), T[None].repeat(b, 1, 1, 1)
    seg = (torch.arange(H)[:, None] // 6 * 8 + torch.arange(W)[None, :] // 6).expand(b, 6, H, W).clone()
    seg[:, :, :3] = -1
    return K, T, seg


def _logits(seed, b=2):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 18, *GRID.shape, generator=g) * 2


def test_named_weighted_losses_zero_for_equal_models_and_positive_otherwise():
    K, T, seg = _batch()
    rd = RenderedDistillation(GRID, num_rays=2000)
    t = _logits(0)
    same = rd(t, t.clone(), K, T, (H, W), segments=seg, generator=torch.Generator().manual_seed(0))
    assert set(same) == {"loss_rdc", "loss_sad", "loss_kl"}
    assert all(v.item() == pytest.approx(0.0, abs=1e-6) for v in same.values())
    s = _logits(1)
    diff = rd(t, s, K, T, (H, W), segments=seg, generator=torch.Generator().manual_seed(0))
    assert all(v.item() > 1e-4 for v in diff.values())
    # weights are applied: halving lambda_rdc halves loss_rdc on the same rays
    rd2 = RenderedDistillation(GRID, num_rays=2000, lambda_rdc=50.0)
    half = rd2(t, s, K, T, (H, W), segments=seg, generator=torch.Generator().manual_seed(0))
    assert half["loss_rdc"].item() == pytest.approx(diff["loss_rdc"].item() / 2, rel=1e-5)


def test_no_gradient_reaches_the_teacher():
    K, T, seg = _batch()
    t = _logits(0).requires_grad_()
    s = _logits(1).requires_grad_()
    rd = RenderedDistillation(GRID, num_rays=1500, lambda_silog=1.0)
    losses = rd(t, s, K, T, (H, W), segments=seg)
    sum(losses.values()).backward()
    assert t.grad is None
    assert s.grad is not None and s.grad.abs().sum() > 0 and torch.isfinite(s.grad).all()


def test_switches_fp16_and_errors():
    K, T, seg = _batch(1)
    t, s = _logits(0, 1), _logits(1, 1)
    only_rdc = RenderedDistillation(GRID, num_rays=500, lambda_sad=0, lambda_kl=0)
    assert set(only_rdc(t, s, K, T, (H, W))) == {"loss_rdc"}
    half = RenderedDistillation(GRID, num_rays=500)(t.half().float(), s.half().float(), K, T, (H, W), segments=seg)
    assert all(torch.isfinite(v) for v in half.values())
    free = torch.full_like(t, -10.0)
    free[:, 17] = 10.0  # all-free volumes
    out = RenderedDistillation(GRID, num_rays=500)(free, free.clone(), K, T, (H, W), segments=seg)
    assert all(torch.isfinite(v) and v.item() == pytest.approx(0.0, abs=1e-6) for v in out.values())
    with pytest.raises(ValueError, match="SAD needs segments"):
        RenderedDistillation(GRID, num_rays=10)(t, s, K, T, (H, W))
    with pytest.raises(ValueError, match="segments must be"):
        RenderedDistillation(GRID, num_rays=10)(t, s, K, T, (H, W), segments=seg[..., :-1])
    with pytest.raises(ValueError, match="must match"):
        RenderedDistillation(GRID, num_rays=10)(t, s[:, :17], K, T, (H, W), segments=seg)
    with pytest.raises(ValueError, match="lambda_rdc"):
        RenderedDistillation(GRID, lambda_rdc=float("nan"))


def test_rays_restricted_to_a_pixel_mask_and_kept_renders():
    K, T, seg = _batch(1)
    mask = torch.zeros(1, 6, H, W, dtype=torch.bool)
    mask[0, 2, 10:14, 20:30] = True
    rd = RenderedDistillation(GRID, num_rays=1000, keep_renders=True)
    rd(_logits(0, 1), _logits(1, 1), K, T, (H, W), segments=seg, pixel_mask=mask)
    assert len(rd.last.rays) == 40 and (rd.last.rays.view == 2).all()
    assert rd.last.teacher.weights.shape == rd.last.student.weights.shape


def test_bin_reduction_divides_rdc_by_bins_and_kl_by_classes():
    from radocc.distill import rdc_loss

    K, T, seg = _batch()
    t, s = _logits(0), _logits(1)
    kw = dict(segments=seg)
    ray_mean = RenderedDistillation(GRID, num_rays=500, keep_renders=True)
    a = ray_mean(t, s, K, T, (H, W), generator=torch.Generator().manual_seed(4), **kw)
    per_bin = RenderedDistillation(GRID, num_rays=500, kl_reduction="bin", keep_renders=True)
    b = per_bin(t, s, K, T, (H, W), generator=torch.Generator().manual_seed(4), **kw)
    assert b["loss_sad"].item() == pytest.approx(a["loss_sad"].item(), rel=1e-6)  # SAD has no bins
    assert b["loss_kl"].item() == pytest.approx(a["loss_kl"].item() / 17, rel=1e-5)
    # RDC: the same rays and samples, each ray's KL divided by its own N + 1
    r = per_bin.last
    idx = r.teacher.samples.ray_indices
    args = (r.teacher.weights, r.teacher.escaped, r.student.weights, r.student.escaped, idx, len(r.rays))
    assert a["loss_rdc"].item() == pytest.approx(100 * rdc_loss(*args).item(), rel=1e-5)
    assert b["loss_rdc"].item() == pytest.approx(100 * rdc_loss(*args, reduction="bin").item(), rel=1e-5)
    counts = torch.bincount(idx, minlength=len(r.rays))
    assert counts.max() > counts[counts > 0].min()  # rays of different lengths
    assert b["loss_rdc"].item() < a["loss_rdc"].item() / (counts.min().item() + 1) + 1e-6
    with pytest.raises(ValueError, match="kl_reduction"):
        RenderedDistillation(GRID, kl_reduction="sum")


def test_ray_class_weights_by_hand():
    from radocc.distill import ray_class_weights

    # rays: car, car, road, escaped (its argmax would be car) -> groups of 2, 2, 1, 1
    sem = torch.tensor([[5.0, 0.0], [4.0, 1.0], [0.0, 3.0], [9.0, 0.0]])
    esc = torch.tensor([0.0, 0.1, 0.2, 0.9])
    w = ray_class_weights(sem, esc, 1.0)
    assert torch.allclose(w, torch.tensor([2 / 3, 2 / 3, 4 / 3, 4 / 3]))  # 1/n_g scaled to mean 1
    assert torch.allclose(ray_class_weights(sem, esc, 0.0), torch.ones(4))
    half = ray_class_weights(sem, esc, 0.5)
    assert half.mean().item() == pytest.approx(1.0) and half[2] / half[0] == pytest.approx(2 ** 0.5)
    assert ray_class_weights(sem[:0], esc[:0]).shape == (0,)
    with pytest.raises(ValueError, match="power"):
        ray_class_weights(sem, esc, -1.0)
    with pytest.raises(ValueError, match="escaped"):
        ray_class_weights(sem, esc[:3])


def test_ray_balance_weights_rdc_and_kl_by_the_teachers_class_and_leaves_sad():
    from radocc.distill import ray_class_weights, rdc_loss, semantic_kl_loss

    K, T, seg = _batch()
    t, s = _logits(0), _logits(1)
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    plain = RenderedDistillation(GRID, num_rays=600, kl_reduction="bin")
    a = plain(t, s, K, T, (H, W), segments=seg, generator=gen())
    off = RenderedDistillation(GRID, num_rays=600, kl_reduction="bin", ray_balance=0.0)
    assert all(off(t, s, K, T, (H, W), segments=seg, generator=gen())[k].item() == pytest.approx(v.item(), rel=1e-6)
               for k, v in a.items())
    bal = RenderedDistillation(GRID, num_rays=600, kl_reduction="bin", ray_balance=1.0, keep_renders=True)
    b = bal(t, s, K, T, (H, W), segments=seg, generator=gen())
    r = bal.last
    w = ray_class_weights(r.teacher.semantics, r.teacher.escaped, 1.0)
    assert w.max() > 2 * w.min()  # the classes are not balanced on these rays
    args = (r.teacher.weights, r.teacher.escaped, r.student.weights, r.student.escaped, r.teacher.samples.ray_indices,
            len(r.rays))
    assert b["loss_rdc"].item() == pytest.approx(100 * rdc_loss(*args, reduction="bin", ray_weights=w).item(), rel=1e-5)
    assert b["loss_kl"].item() == pytest.approx(
        10 * semantic_kl_loss(r.teacher.semantics, r.student.semantics, "bin", w).item(), rel=1e-5)
    assert b["loss_rdc"].item() != pytest.approx(a["loss_rdc"].item(), rel=1e-3)
    assert b["loss_sad"].item() == pytest.approx(a["loss_sad"].item(), rel=1e-6)
    # RDC alone: the teacher's semantics are rendered for the weights even though no semantic loss is on
    rdc_only = RenderedDistillation(GRID, num_rays=600, lambda_sad=0, lambda_kl=0, ray_balance=1.0)
    assert set(rdc_only(t, s, K, T, (H, W), generator=gen())) == {"loss_rdc"}
    with pytest.raises(ValueError, match="ray_balance"):
        RenderedDistillation(GRID, ray_balance=-0.5)


def test_the_authors_configuration_renders_n_samples_on_every_masked_pixel():
    import math

    from radocc.ops import authors_num_samples

    K, T, seg = _batch(1)
    mask = torch.zeros(1, 6, H, W, dtype=torch.bool)
    mask[0, :, 8:12, 10:30:3] = True
    rd = RenderedDistillation(GRID, num_rays=0, sampler="fixed", rdc_variant="authors", rdc_temperature=10.0,
                              kl_reduction="bin", density_mode="softplus", lambda_sad=0.0, lambda_rdc=1.0,
                              lambda_kl=1.0, keep_renders=True, fixed_drop_outside=False)
    t, s = _logits(0, 1), _logits(1, 1)
    out = rd(t, s, K, T, (H, W), pixel_mask=mask)
    r = rd.last
    n = authors_num_samples(GRID)  # int(norm([21, 21, 5]) / 0.5) + 1
    assert n == int(math.sqrt(21**2 + 21**2 + 5**2) / 0.5) + 1
    assert len(r.rays) == int(mask.sum()) and r.student.samples.ray_counts.unique().tolist() == [n]
    wt = r.teacher.weights.view(-1, n).double()
    ws = r.student.weights.view(-1, n).double()
    outside = r.student.samples.coef.abs().sum(1).view(-1, n) == 0
    assert outside.any() and bool((ws[outside] == 0).all())  # out-of-box bins: weight 0, still counted
    # mmdet's KD-KL on the (rays, N) weights at T = 10, from its formula
    p = torch.softmax(wt / 10, 1)
    ref = (p * (torch.log_softmax(wt / 10, 1) - torch.log_softmax(ws / 10, 1))).mean(1).mean() * 100
    assert out["loss_rdc"].item() == pytest.approx(ref.item(), rel=1e-6)
    ref_kl = torch.nn.functional.kl_div(torch.log_softmax(r.student.semantics, 1), torch.softmax(r.teacher.semantics, 1))
    assert out["loss_kl"].item() == pytest.approx(ref_kl.item(), rel=1e-5)  # F.kl_div's default 'mean'
    same = rd(t, t.clone(), K, T, (H, W), pixel_mask=mask)
    assert same["loss_rdc"].item() == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="num_rays must be >= 0"):
        RenderedDistillation(GRID, num_rays=-1)
    with pytest.raises(ValueError, match="sampler must be one of"):
        RenderedDistillation(GRID, sampler="cone")


@pytest.mark.parametrize("variant", ["authors", "kl"])
def test_fixed_sampler_without_its_outside_samples_gives_the_same_losses_and_gradients(variant):
    """The fast path (samples outside the box left out, counted back into the RDC) against the reference
    (all N samples of every ray rendered), float64: losses and the student's logit gradients."""
    K, T, seg = _batch(1)
    mask = torch.zeros(1, 6, H, W, dtype=torch.bool)
    mask[0, :, 4:16:2, 2:40:3] = True
    t, s = _logits(0, 1).double(), _logits(1, 1).double()
    out, grads = {}, {}
    for drop in (False, True):
        rd = RenderedDistillation(GRID, num_rays=0, sampler="fixed", rdc_variant=variant, rdc_temperature=10.0,
                                  kl_reduction="bin", density_mode="softplus", lambda_rdc=1.0, lambda_sad=1.0,
                                  lambda_kl=1.0, lambda_silog=1.0, keep_renders=True, fixed_drop_outside=drop)
        x = s.clone().requires_grad_()
        losses = rd(t, x, K.double(), T.double(), (H, W), segments=seg, pixel_mask=mask)
        sum(losses.values()).backward()
        out[drop], grads[drop] = {k: v.item() for k, v in losses.items()}, x.grad
        kept = rd.last.student.samples.num_samples
        if drop:
            assert kept < 0.9 * full  # some samples were outside and are gone
        else:
            full = kept
    assert set(out[True]) == {"loss_rdc", "loss_sad", "loss_kl", "loss_silog"}
    for k in out[False]:
        assert out[True][k] == pytest.approx(out[False][k], rel=1e-9, abs=1e-15), k
    assert torch.allclose(grads[True], grads[False], rtol=1e-9, atol=1e-15)
