"""[student] frozen_stages: mmdet's meaning on the ResNet backbone (stem + layer1..k untrained, their batch
norms in eval mode), the student's alone (the teacher's camera branch trains every stage)."""
import dataclasses

import pytest
import torch

from radocc.models import FusionTeacher, build_student, load_config
from radocc.models.layers import ImageBackbone


def _bn_stats(module: torch.nn.Module) -> list[torch.Tensor]:
    return [b.clone() for m in module.modules() if isinstance(m, torch.nn.BatchNorm2d)
            for b in (m.running_mean, m.running_var)]


@pytest.mark.parametrize("k, frozen", [(-1, []), (0, ["conv1", "bn1"]), (2, ["conv1", "bn1", "layer1", "layer2"])])
def test_frozen_stages_take_no_gradient_and_keep_their_statistics(k, frozen):
    torch.manual_seed(0)
    bb = ImageBackbone("resnet18", None, (64, 96), c3=True, frozen_stages=k).train()
    parts = {"conv1": bb.stem[0], "bn1": bb.stem[1], "layer1": bb.stem[4], "layer2": bb.stem[5],
             "layer3": bb.c4, "layer4": bb.c5}
    before = {n: [p.clone() for p in m.parameters()] for n, m in parts.items()}
    stats = {n: _bn_stats(m) for n, m in parts.items()}
    opt = torch.optim.SGD([p for p in bb.parameters() if p.requires_grad], lr=0.1)
    sum(f.square().mean() for f in bb(torch.randn(2, 3, 64, 96))).backward()
    opt.step()
    for name, m in parts.items():
        is_frozen = name in frozen
        assert all(p.requires_grad != is_frozen for p in m.parameters()), name
        assert all(p.grad is None for p in m.parameters()) == is_frozen, name
        same_weights = all(torch.equal(a, b) for a, b in zip(before[name], m.parameters()))
        assert same_weights == is_frozen, name
        if name != "conv1":  # conv1 has no batch norm of its own
            same_stats = all(torch.equal(a, b) for a, b in zip(stats[name], _bn_stats(m)))
            assert same_stats == is_frozen, name
    # a frozen stage stays in eval mode whatever train() is asked; the rest follows it
    assert all(not m.training for n in frozen for m in parts[n].modules())
    assert bb.c5.training and bb.train(False).c5.training is False


def test_frozen_stages_are_the_students_alone_and_bad_values_are_refused():
    cfg = load_config("tiny")
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, frozen_stages=1, backbone="resnet18"))
    student = build_student(cfg)
    assert not any(p.requires_grad for p in student.backbone.stem[4].parameters())
    assert all(p.requires_grad for p in student.backbone.stem[5].parameters())
    teacher = FusionTeacher(cfg)
    assert all(p.requires_grad for p in teacher.camera.backbone.parameters())
    tpv = load_config("tpv_tiny")
    tpv = build_student(dataclasses.replace(tpv, student=dataclasses.replace(tpv.student, frozen_stages=0)))
    assert not any(p.requires_grad for p in tpv.backbone.stem[0].parameters())  # the TPV student's backbone too
    assert all(p.requires_grad for p in tpv.backbone.stem[4].parameters())
    with pytest.raises(ValueError, match="frozen_stages must be in -1..4"):
        ImageBackbone("resnet18", None, (64, 96), frozen_stages=5)
    with pytest.raises(ValueError, match="implemented for ResNet"):
        ImageBackbone("swin_tiny_patch4_window7_224", None, (224, 224), frozen_stages=1)
