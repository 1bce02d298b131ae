import pytest
import torch
import torch.nn.functional as F

from radocc.distill import RSCLoss, rsc_loss, sad_loss, segment_affinity, segment_embeddings, semantic_kl_loss


def _affinity_by_hand(E):
    M, C = E.shape
    A = torch.zeros(C, M, M)
    for r in range(C):
        for i in range(M):
            for j in range(M):
                A[r, i, j] = E[i, r] * E[j, r] / (E[i].norm() * E[j].norm())
    return A


def test_three_segments_two_classes_by_hand():
    # 6 rays in one view; segments 0, 1, 2 get rays {0, 1}, {2}, {3, 4}; ray 5 has no segment
    st = torch.tensor([[1.0, 0.0], [3.0, 2.0], [0.0, 1.0], [1.0, 1.0], [3.0, 1.0], [9.0, 9.0]])
    ss = torch.tensor([[1.0, 1.0], [1.0, 1.0], [2.0, 0.0], [0.5, 1.0], [0.5, 2.0], [-9.0, 9.0]])
    seg = torch.tensor([0, 0, 1, 2, 2, -1])
    view = torch.zeros(6, dtype=torch.long)
    Et = torch.stack([st[:2].mean(0), st[2], st[3:5].mean(0)])
    Es = torch.stack([ss[:2].mean(0), ss[2], ss[3:5].mean(0)])
    emb, gv = segment_embeddings(st, seg, view)
    assert torch.allclose(emb, Et)
    assert torch.allclose(segment_affinity(Et), _affinity_by_hand(Et))
    expected = ((_affinity_by_hand(Et) - _affinity_by_hand(Es)) ** 2).sum() / (2 * 3**2)
    assert sad_loss(st, ss, seg, view).item() == pytest.approx(expected.item(), rel=1e-6)


def test_zero_when_equal_positive_otherwise_and_invariant_to_relabelling():
    torch.manual_seed(0)
    st, ss = torch.randn(200, 17), torch.randn(200, 17)
    seg = torch.randint(-1, 12, (200,))
    view = torch.randint(0, 3, (200,))
    assert sad_loss(st, st, seg, view).item() == pytest.approx(0.0, abs=1e-12)
    base = sad_loss(st, ss, seg, view)
    assert base > 0
    perm = torch.randperm(12) + 40  # new, arbitrary ids
    relabelled = torch.where(seg >= 0, perm[seg.clamp(min=0)], seg)
    assert sad_loss(st, ss, relabelled, view).item() == pytest.approx(base.item(), rel=1e-6)


def test_views_are_averaged_and_unsampled_segments_do_not_exist():
    torch.manual_seed(1)
    st, ss = torch.randn(40, 4), torch.randn(40, 4)
    seg = torch.randint(0, 5, (40,))
    v0 = torch.zeros(20, dtype=torch.long)
    l0 = sad_loss(st[:20], ss[:20], seg[:20], v0)
    l1 = sad_loss(st[20:], ss[20:], seg[20:], v0)
    both = sad_loss(st, ss, seg, torch.cat([v0, v0 + 1]))
    assert both.item() == pytest.approx((l0.item() + l1.item()) / 2, rel=1e-6)


def test_no_nan_with_empty_single_zero_and_fp16_inputs():
    st, ss = torch.randn(5, 3), torch.randn(5, 3, requires_grad=True)
    none = sad_loss(st, ss, torch.full((5,), -1), torch.zeros(5, dtype=torch.long))
    assert none.item() == 0.0
    single = sad_loss(st, ss, torch.zeros(5, dtype=torch.long), torch.zeros(5, dtype=torch.long))
    assert torch.isfinite(single)
    zeros = sad_loss(torch.zeros(5, 3), torch.zeros(5, 3, requires_grad=True), torch.arange(5), torch.zeros(5, dtype=torch.long))
    zeros.backward()
    assert torch.isfinite(zeros)
    half = rsc_loss(st.half(), ss.detach().half(), torch.arange(5), torch.zeros(5, dtype=torch.long))
    assert torch.isfinite(half)
    loss = rsc_loss(st, ss, torch.arange(5) % 2, torch.zeros(5, dtype=torch.long))
    loss.backward()
    assert torch.isfinite(ss.grad).all()


def test_semantic_kl_direction_and_rsc_combination():
    torch.manual_seed(2)
    st, ss = torch.randn(30, 5), torch.randn(30, 5)
    p, q = F.softmax(st, -1), F.softmax(ss, -1)
    expected = (p * (p / q).log()).sum(-1).mean()
    assert semantic_kl_loss(st, ss).item() == pytest.approx(expected.item(), rel=1e-5)
    assert semantic_kl_loss(st, st).item() == pytest.approx(0.0, abs=1e-7)
    seg, view = torch.randint(0, 4, (30,)), torch.zeros(30, dtype=torch.long)
    assert RSCLoss(omega=0.3)(st, ss, seg, view).item() == pytest.approx(
        sad_loss(st, ss, seg, view).item() + 0.3 * expected.item(), rel=1e-5
    )


def test_gradient_reaches_the_student_only():
    st = torch.randn(10, 4, requires_grad=True)
    ss = torch.randn(10, 4, requires_grad=True)
    rsc_loss(st, ss, torch.arange(10) % 3, torch.zeros(10, dtype=torch.long)).backward()
    assert st.grad is None and ss.grad.abs().sum() > 0


def test_semantic_kl_bin_reduction_equals_torch_kl_div_mean():
    from radocc.distill import SemanticKLLoss

    torch.manual_seed(3)
    st, ss = torch.randn(30, 17), torch.randn(30, 17)
    expected = F.kl_div(F.log_softmax(ss, -1), F.softmax(st, -1), reduction="mean")
    assert semantic_kl_loss(st, ss, "bin").item() == pytest.approx(expected.item(), rel=1e-5)
    assert SemanticKLLoss("bin")(st, ss).item() == pytest.approx(semantic_kl_loss(st, ss).item() / 17, rel=1e-5)
    with pytest.raises(ValueError, match="kl reduction"):
        semantic_kl_loss(st, ss, "sum")


def test_semantic_kl_ray_weights_give_the_weighted_mean():
    g = torch.Generator().manual_seed(3)
    st, ss = torch.randn(5, 4, generator=g), torch.randn(5, 4, generator=g)
    per_ray = torch.stack([semantic_kl_loss(st[i:i + 1], ss[i:i + 1]) for i in range(5)])
    w = torch.tensor([1.0, 2.0, 0.0, 4.0, 1.0])
    got = semantic_kl_loss(st, ss, ray_weights=w)
    assert got.item() == pytest.approx(((per_ray * w).sum() / w.sum()).item(), rel=1e-6)
    assert semantic_kl_loss(st, ss, "bin", w).item() == pytest.approx(got.item() / 4, rel=1e-6)
    assert semantic_kl_loss(st, ss, ray_weights=torch.ones(5)).item() == pytest.approx(
        semantic_kl_loss(st, ss).item(), rel=1e-7)
    with pytest.raises(ValueError, match="ray_weights"):
        semantic_kl_loss(st, ss, ray_weights=torch.ones(4))
    ss64 = ss.double().requires_grad_()
    torch.autograd.gradcheck(lambda q: semantic_kl_loss(st.double(), q, ray_weights=w.double()), (ss64,),
                                 eps=1e-3, atol=1e-3, rtol=1e-2)  # computed in float32
