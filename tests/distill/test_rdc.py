import math

import pytest
import torch

from radocc.distill import RDCLoss, rdc_loss

RAY = torch.tensor([0, 0, 0, 1, 1, 1])


def _pair():
    wt = torch.tensor([0.1, 0.6, 0.2, 0.0, 0.5, 0.3])
    et = torch.tensor([0.1, 0.2])
    ws = torch.tensor([0.3, 0.3, 0.2, 0.2, 0.2, 0.2])
    es = torch.tensor([0.2, 0.4])
    return wt, et, ws, es


def _kl(p, q):
    return sum(pi * math.log(pi / qi) for pi, qi in zip(p, q) if pi > 0)


def test_hand_computed_two_rays_three_samples():
    wt, et, ws, es = _pair()
    expected = 0.5 * (
        _kl([0.1, 0.6, 0.2, 0.1], [0.3, 0.3, 0.2, 0.2]) + _kl([0.0, 0.5, 0.3, 0.2], [0.2, 0.2, 0.2, 0.4])
    )
    got = rdc_loss(wt, et, ws, es, RAY, smoothing=0.0)
    assert got.item() == pytest.approx(expected, rel=1e-6)
    # the default smoothing (1e-6) changes nothing measurable here
    assert rdc_loss(wt, et, ws, es, RAY).item() == pytest.approx(expected, rel=1e-4)


def test_zero_iff_equal_and_direction_is_teacher_to_student():
    wt, et, ws, es = _pair()
    assert rdc_loss(wt, et, wt, et, RAY).item() == pytest.approx(0.0, abs=1e-9)
    forward = rdc_loss(wt, et, ws, es, RAY, smoothing=0.0)
    backward = rdc_loss(ws, es, wt, et, RAY, smoothing=0.0)
    assert forward > 0 and backward > 0
    expected_forward = 0.5 * (_kl([0.1, 0.6, 0.2, 0.1], [0.3, 0.3, 0.2, 0.2]) + _kl([0.0, 0.5, 0.3, 0.2], [0.2, 0.2, 0.2, 0.4]))
    assert forward.item() == pytest.approx(expected_forward, rel=1e-6)
    assert abs(forward.item() - backward.item()) > 1e-3


def test_gradient_reaches_the_student_only():
    wt, et, ws, es = (t.clone().requires_grad_() for t in _pair())
    rdc_loss(wt, et, ws, es, RAY).backward()
    assert wt.grad is None and et.grad is None
    assert ws.grad is not None and ws.grad.abs().sum() > 0 and es.grad.abs().sum() > 0


def test_softmax_variant():
    wt, et, ws, es = _pair()
    T = 0.5
    expected = 0.0
    for r in range(2):
        p = torch.softmax(wt[RAY == r] / T, 0)
        q = torch.softmax(ws[RAY == r] / T, 0)
        expected += (p * (p / q).log()).sum().item() / 2
    got = RDCLoss("softmax", temperature=T)(wt, et, ws, es, RAY)
    assert RDCLoss("authors_softmax", temperature=T)(wt, et, ws, es, RAY).item() == got.item()  # the old name reads
    assert got.item() == pytest.approx(expected, rel=1e-5)
    with pytest.raises(ValueError, match="rdc variant"):
        rdc_loss(wt, et, ws, es, RAY, variant="l2")


def test_finite_with_zero_weights_free_volumes_and_fp16():
    wt, et, ws, es = _pair()
    zero_student = torch.zeros_like(ws).requires_grad_()
    loss = rdc_loss(wt, et, zero_student, torch.ones_like(es), RAY)
    loss.backward()
    assert torch.isfinite(loss) and loss > 0 and torch.isfinite(zero_student.grad).all()
    # all-free volumes: every weight 0, everything escapes -> 0, not NaN
    free = rdc_loss(torch.zeros(6), torch.ones(2), torch.zeros(6), torch.ones(2), RAY)
    assert free.item() == 0.0
    half = rdc_loss(wt.half(), et.half(), ws.half(), es.half(), RAY)
    assert torch.isfinite(half) and half.dtype == torch.float32
    # rays without samples do not count; no samples at all gives 0
    assert rdc_loss(torch.zeros(0), torch.ones(3), torch.zeros(0), torch.ones(3), torch.zeros(0, dtype=torch.long)).item() == 0.0


def test_bin_reduction_is_the_mean_over_ray_bin_terms():
    """``reduction="bin"``: each ray's KL / its bin count, i.e. F.kl_div(reduction="mean") per ray."""
    import torch.nn.functional as F

    wt, et, ws, es = _pair()
    p = [torch.tensor([0.1, 0.6, 0.2, 0.1]), torch.tensor([0.0, 0.5, 0.3, 0.2])]
    q = [torch.tensor([0.3, 0.3, 0.2, 0.2]), torch.tensor([0.2, 0.2, 0.2, 0.4])]
    expected = sum(F.kl_div(qi.log(), pi, reduction="mean") for pi, qi in zip(p, q)) / 2
    got = rdc_loss(wt, et, ws, es, RAY, smoothing=0.0, reduction="bin")
    assert got.item() == pytest.approx(expected.item(), rel=1e-6)
    assert got.item() == pytest.approx(rdc_loss(wt, et, ws, es, RAY, smoothing=0.0).item() / 4, rel=1e-6)
    # rays of different lengths: each is divided by its own N + 1
    ray = torch.tensor([0, 0, 0, 0, 0, 1])
    per_ray = torch.stack([rdc_loss(wt[:5], et[:1], ws[:5], es[:1], torch.zeros(5, dtype=torch.long), smoothing=0.0) / 6,
                           rdc_loss(wt[5:], et[1:], ws[5:], es[1:], torch.zeros(1, dtype=torch.long), smoothing=0.0) / 2])
    got = rdc_loss(wt, et, ws, es, ray, smoothing=0.0, reduction="bin")
    assert got.item() == pytest.approx(per_ray.mean().item(), rel=1e-6)
    # the authors' form: softmax over the N samples, mean over N (mmdet's KD loss, .mean(1))
    soft = RDCLoss("softmax", reduction="bin")(wt, et, ws, es, RAY)
    full = RDCLoss("softmax")(wt, et, ws, es, RAY)
    assert soft.item() == pytest.approx(full.item() / 3, rel=1e-6)
    with pytest.raises(ValueError, match="kl reduction"):
        rdc_loss(wt, et, ws, es, RAY, reduction="sum")



def test_ray_weights_give_the_weighted_mean_of_per_ray_kls():
    wt, et, ws, es = _pair()
    k0 = _kl([0.1, 0.6, 0.2, 0.1], [0.3, 0.3, 0.2, 0.2])
    k1 = _kl([0.0, 0.5, 0.3, 0.2], [0.2, 0.2, 0.2, 0.4])
    got = rdc_loss(wt, et, ws, es, RAY, smoothing=0.0, ray_weights=torch.tensor([3.0, 1.0]))
    assert got.item() == pytest.approx((3 * k0 + k1) / 4, rel=1e-6)
    ones = rdc_loss(wt, et, ws, es, RAY, ray_weights=torch.ones(2))
    assert ones.item() == pytest.approx(rdc_loss(wt, et, ws, es, RAY).item(), rel=1e-7)
    # a ray with no sample does not count, whatever its weight
    ray = torch.tensor([0, 0, 0, 2, 2, 2])
    three = rdc_loss(wt, torch.tensor([0.1, 0.5, 0.2]), ws, torch.tensor([0.2, 0.5, 0.4]), ray, smoothing=0.0,
                     ray_weights=torch.tensor([3.0, 100.0, 1.0]))
    assert three.item() == pytest.approx((3 * k0 + k1) / 4, rel=1e-6)
    with pytest.raises(ValueError, match="ray_weights"):
        rdc_loss(wt, et, ws, es, RAY, ray_weights=torch.ones(3))
    w64 = ws.double().requires_grad_()
    e64 = es.double().requires_grad_()
    torch.autograd.gradcheck(
        lambda a, b: rdc_loss(wt.double(), et.double(), a, b, RAY, ray_weights=torch.tensor([3.0, 1.0])), (w64, e64),
        eps=1e-3, atol=1e-3, rtol=1e-2,  # the loss computes in float32 whatever its input
    )


def _authors_reference(w_teacher, w_student, T):
    """mmdet's KnowledgeDistillationKLDivLoss on (rays, N) render weights, written from its formula in
    float64: target = softmax(w_T / T), KL with log_softmax(w_S / T), reduction 'none', .mean(1),
    times T^2, mean over rays."""
    out = 0.0
    for wt_r, ws_r in zip(w_teacher.tolist(), w_student.tolist()):
        zt = [x / T for x in wt_r]
        zs = [x / T for x in ws_r]
        lt = math.log(sum(math.exp(z) for z in zt))
        ls = math.log(sum(math.exp(z) for z in zs))
        p = [math.exp(z - lt) for z in zt]
        out += sum(pi * ((a - lt) - (b - ls)) for pi, a, b in zip(p, zt, zs)) / len(p) * T * T
    return out / len(w_teacher)


@pytest.mark.parametrize("T", [1.0, 10.0])
def test_authors_variant_equals_mmdet_kd_kl_on_fixed_samples(T):
    g = torch.Generator().manual_seed(0)
    r, n = 5, 7
    wt = torch.rand(r, n, generator=g, dtype=torch.float64) / n
    ws = torch.rand(r, n, generator=g, dtype=torch.float64) / n
    wt[:, -2:] = 0.0  # samples outside the box: weight 0, and they stay in the softmax and the mean
    ws[:, -2:] = 0.0
    ray = torch.arange(r).repeat_interleave(n)
    got = rdc_loss(wt.reshape(-1), torch.zeros(r), ws.reshape(-1), torch.zeros(r), ray, variant="authors", temperature=T)
    assert got.item() == pytest.approx(_authors_reference(wt, ws, T), rel=1e-6)  # (the loss is ~1e-5 at T = 10)
    # the bin mean is part of the variant; kl_reduction does not change it
    again = rdc_loss(wt.reshape(-1), torch.zeros(r), ws.reshape(-1), torch.zeros(r), ray, variant="authors",
                     temperature=T, reduction="bin")
    assert again.item() == got.item()
    # at T = 1 it is the old softmax variant with the bin mean; at T = 10 it differs by T^2 besides the tempering
    soft = rdc_loss(wt.reshape(-1), torch.zeros(r), ws.reshape(-1), torch.zeros(r), ray, variant="softmax",
                    temperature=T, reduction="bin")
    assert got.item() == pytest.approx(soft.item() * T * T, rel=1e-6)


@pytest.mark.parametrize("variant,reduction", [("authors", "bin"), ("softmax", "ray"), ("kl", "ray"), ("kl", "bin")])
def test_num_bins_counts_the_missing_weight_zero_bins_back_in(variant, reduction):
    """Rays of N bins whose weight-0 tail is not given (the fixed sampler's samples outside the box):
    with num_bins = N the loss and its gradient at the given bins equal those on all N bins, and a ray
    with no sample given still counts in the mean. (The missing bins' own gradient is dropped: in a
    render it reaches no logit, their density coefficient being 0; tests/distill/test_rendered.py.)"""
    g = torch.Generator().manual_seed(3)
    r, n = 6, 9
    kept = torch.tensor([9, 5, 1, 7, 0, 3])
    bins = torch.arange(n)[None, :] < kept[:, None]  # (R, N): the given samples, a prefix of each ray
    wt = torch.rand(r, n, generator=g, dtype=torch.float64) / n * bins
    ws = (torch.rand(r, n, generator=g, dtype=torch.float64) / n * bins).requires_grad_()
    et, es = 1 - wt.sum(1), 1 - ws.detach().sum(1)
    ray = torch.arange(r).repeat_interleave(n)
    full = rdc_loss(wt.reshape(-1), et, ws.reshape(-1), es, ray, variant=variant, temperature=10.0, reduction=reduction)
    (g_full,) = torch.autograd.grad(full, ws)
    m = bins.reshape(-1)
    part = rdc_loss(wt.reshape(-1)[m], et, ws.reshape(-1)[m], es, ray[m], variant=variant, temperature=10.0,
                    reduction=reduction, num_bins=n)
    (g_part,) = torch.autograd.grad(part, ws)
    assert part.item() == pytest.approx(full.item(), rel=1e-9)
    assert torch.allclose(g_part[bins], g_full[bins], rtol=1e-9, atol=1e-15)
    assert bool((g_part[~bins] == 0).all())
    with pytest.raises(ValueError, match="num_bins = 4 is below"):
        rdc_loss(wt.reshape(-1)[m], et, ws.reshape(-1)[m], es, ray[m], variant=variant, num_bins=4)


def test_rdc_temperature_must_be_positive():
    wt, et, ws, es = _pair()
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="temperature must be a finite number > 0"):
            rdc_loss(wt, et, ws, es, RAY, variant="authors", temperature=bad)
    with pytest.raises(ValueError, match="rdc variant must be one of"):
        rdc_loss(wt, et, ws, es, RAY, variant="author")
