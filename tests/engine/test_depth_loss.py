import math

import torch

from radocc.engine.module import depth_loss


def test_uniform_distribution_has_the_analytic_bce():
    d = 8
    probs = torch.full((1, 2, d, 3, 4), 1.0 / d, dtype=torch.float64)
    bins = torch.full((1, 2, 3, 4), -1)
    bins[0, 0, 1, 2], bins[0, 1, 0, 0] = 3, 7
    expect = -math.log(1 / d) - (d - 1) * math.log(1 - 1 / d)  # per pixel with a point
    torch.testing.assert_close(depth_loss(probs, bins), torch.tensor(expect, dtype=torch.float64))


def test_right_bin_costs_nothing_and_no_points_cost_zero():
    probs = torch.zeros(1, 1, 5, 2, 2)
    probs[0, 0, 2] = 1.0
    bins = torch.full((1, 1, 2, 2), 2)
    assert float(depth_loss(probs, bins)) < 1e-6
    logits = torch.randn(1, 1, 5, 2, 2, requires_grad=True)
    loss = depth_loss(logits.softmax(2), torch.full((1, 1, 2, 2), -1))
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert torch.count_nonzero(logits.grad) == 0


def test_gradient_moves_mass_to_the_target_bin():
    logits = torch.zeros(1, 1, 6, 1, 1, requires_grad=True)
    depth_loss(logits.softmax(2), torch.tensor([[[[4]]]])).backward()
    g = logits.grad[0, 0, :, 0, 0]
    assert g[4] < 0 and bool((g[torch.arange(6) != 4] > 0).all())
