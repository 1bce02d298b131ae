"""Lovasz-softmax on hand-computed cases."""
import pytest
import torch

from radocc.ops.lovasz import lovasz_softmax


def test_hand_computed_two_points():
    probs = torch.tensor([[0.8, 0.2], [0.4, 0.6]], dtype=torch.float64)
    # one class present: errors 0.2, 0.6 -> sorted 0.6, 0.2; Jaccard steps 0.5, 0.5 -> 0.4
    assert float(lovasz_softmax(probs, torch.tensor([0, 0]))) == pytest.approx(0.4)
    # both present: class 0 -> 0.4 * 0.5 + 0.2 * 0.5 = 0.3; class 1 -> 0.4 * 1 + 0.2 * 0 = 0.4; mean 0.35
    assert float(lovasz_softmax(probs, torch.tensor([0, 1]))) == pytest.approx(0.35)


def test_perfect_prediction_is_zero_and_ignored_points_do_not_count():
    probs = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]], dtype=torch.float64)
    assert float(lovasz_softmax(probs, torch.tensor([0, 1, -1]), ignore=-1)) == 0.0
    assert float(lovasz_softmax(probs[:0], torch.tensor([], dtype=torch.long))) == 0.0


def test_it_is_the_jaccard_loss_on_one_hot_predictions():
    """On hard (one-hot) predictions the Lovasz extension equals 1 - IoU per class."""
    g = torch.Generator().manual_seed(0)
    labels = torch.randint(0, 3, (40,), generator=g)
    pred = torch.randint(0, 3, (40,), generator=g)
    probs = torch.nn.functional.one_hot(pred, 3).double()
    want = []
    for c in labels.unique():
        inter = ((pred == c) & (labels == c)).sum()
        union = ((pred == c) | (labels == c)).sum()
        want.append(1 - inter / union)
    assert float(lovasz_softmax(probs, labels)) == pytest.approx(float(torch.stack(want).double().mean()))


def test_one_sort_for_all_classes_equals_a_loop_over_classes():
    """The vectorised form (every present class sorted in one call) against the paper's Alg. 1 run
    class by class, float64, with absent classes and ignored points."""
    g = torch.Generator().manual_seed(0)
    probs = torch.rand(500, 6, generator=g, dtype=torch.float64).softmax(1).requires_grad_()
    labels = torch.randint(0, 4, (500,), generator=g)  # classes 4 and 5 absent
    labels[::7] = 9  # ignored
    keep = labels != 9
    p, y = probs[keep], labels[keep]
    ref = []
    for c in range(6):
        fg = (y == c).double()
        if fg.sum() == 0:
            continue
        err, perm = torch.sort((fg - p[:, c]).abs(), descending=True)
        gt = fg[perm]
        inter, union = gt.sum() - gt.cumsum(0), gt.sum() + (1 - gt).cumsum(0)
        jac = 1 - inter / union
        ref.append(torch.dot(err, torch.cat([jac[:1], jac[1:] - jac[:-1]])))
    ref = torch.stack(ref).mean()
    got = lovasz_softmax(probs, labels, ignore=9)
    torch.testing.assert_close(got, ref)
    g1, = torch.autograd.grad(got, probs)
    g2, = torch.autograd.grad(ref, probs)
    torch.testing.assert_close(g1, g2)
