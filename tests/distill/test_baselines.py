import math

import pytest
import torch
import torch.nn.functional as F

from radocc.distill import BEVDistillLoss, FeatureKDLoss, ProbKDLoss, feature_kd_loss, prob_kd_loss, silog_loss


def test_prob_kd_is_kl_over_the_class_axis_with_temperature():
    torch.manual_seed(0)
    t, s = torch.randn(2, 18, 3, 4, 2), torch.randn(2, 18, 3, 4, 2)
    T = 2.0
    p, q = F.softmax(t / T, 1), F.softmax(s / T, 1)
    expected = (p * (p / q).log()).sum(1).mean() * T * T
    assert prob_kd_loss(t, s, T).item() == pytest.approx(expected.item(), rel=1e-5)
    assert prob_kd_loss(t, t).item() == pytest.approx(0.0, abs=1e-7)
    # softmax over classes, not space: shuffling voxels the same way in both changes nothing
    perm = torch.randperm(3)
    assert prob_kd_loss(t[:, :, perm], s[:, :, perm], T).item() == pytest.approx(expected.item(), rel=1e-5)
    mask = torch.zeros(2, 3, 4, 2, dtype=torch.bool)
    mask[0, 1, 2, 1] = True
    one = (p * (p / q).log()).sum(1)[0, 1, 2, 1] * T * T
    assert ProbKDLoss(T)(t, s, mask).item() == pytest.approx(one.item(), rel=1e-5)


def test_feature_kd_with_and_without_adapter():
    ft, fs = torch.randn(1, 8, 2, 2, 2), torch.randn(1, 8, 2, 2, 2, requires_grad=True)
    assert feature_kd_loss(ft, fs).item() == pytest.approx(((ft - fs) ** 2).mean().item(), rel=1e-6)
    with pytest.raises(ValueError, match="adapter"):
        feature_kd_loss(ft, torch.randn(1, 4, 2, 2, 2))
    kd = FeatureKDLoss(student_channels=4, teacher_channels=8)
    loss = kd(ft, torch.randn(1, 4, 2, 2, 2))
    loss.backward()
    assert kd.adapter.weight.grad is not None
    bev = BEVDistillLoss(prob_weight=1.0, feature_weight=0.5)
    lt, ls = torch.randn(1, 18, 2, 2, 2), torch.randn(1, 18, 2, 2, 2)
    assert bev(lt, ls, ft, fs).item() == pytest.approx(prob_kd_loss(lt, ls).item() + 0.5 * feature_kd_loss(ft, fs).item(), rel=1e-6)


def test_silog_is_scale_invariant_in_the_stated_way():
    dt = torch.rand(100) * 40 + 1
    # a constant scale c gives g = log c everywhere: sqrt((1 - lambda) (log c)^2)
    assert silog_loss(dt, 2.0 * dt).item() == pytest.approx(math.sqrt(0.15) * math.log(2.0), rel=1e-4)
    assert silog_loss(dt, 2.0 * dt, variance_focus=1.0).item() < 1e-3  # float32 round-off under the sqrt
    assert silog_loss(dt, dt).item() < 1e-5
    valid = torch.zeros(100, dtype=torch.bool)
    assert silog_loss(dt, dt * 3, valid).item() == 0.0


@pytest.mark.parametrize("T", [1.0, 10.0])
def test_prob_kd_along_x_is_the_authors_occupancy_logit_kd(T):
    # The authors' code: mmdet's KnowledgeDistillationKLDivLoss on (B, X, Y, Z, C) logits, whose softmax
    # runs over dim 1 (x); KL 'none', .mean(1), times T^2, mean over the rest. Written here in float64.
    torch.manual_seed(1)
    t, s = torch.randn(2, 5, 4, 3, 2, dtype=torch.float64), torch.randn(2, 5, 4, 3, 2, dtype=torch.float64)
    tb, sb = t.permute(0, 2, 3, 4, 1), s.permute(0, 2, 3, 4, 1)  # (B, X, Y, Z, C)
    target = F.softmax(tb / T, dim=1)
    kd = F.kl_div(F.log_softmax(sb / T, dim=1), target, reduction="none").mean(1) * T * T
    got = prob_kd_loss(t, s, T, axis="x", reduction="mean")
    assert got.item() == pytest.approx(kd.mean().item(), rel=1e-6)
    # the class-axis form with the same reduction is mmdet's loss applied the intended way
    kd_c = F.kl_div(F.log_softmax(sb / T, dim=-1), F.softmax(tb / T, dim=-1), reduction="none").mean(-1) * T * T
    assert prob_kd_loss(t, s, T, axis="class", reduction="mean").item() == pytest.approx(kd_c.mean().item(), rel=1e-6)
    assert ProbKDLoss(T, "x", "mean")(t, s).item() == got.item()
    for kwargs, msg in (({"axis": "y"}, "axis must be one of"), ({"reduction": "max"}, "reduction"),
                        ({"temperature": 0.0}, "temperature must be")):
        with pytest.raises(ValueError, match=msg):
            prob_kd_loss(t, s, **kwargs)
