"""A timm RegNet as the image backbone ([student] backbone = "regnetx_004"): the strides and widths the neck
and lift are built for, ImageNet weights in timm's layout loaded exactly (others refused), channels-last the same
function, and a `radocc pretrain` of it loading into the student and the teacher (a ResNet student refusing it)."""
import dataclasses

import pytest
import torch

from radocc.models import CameraStudent, FusionTeacher, build_student, load_config
from radocc.models.layers import ImageBackbone
from radocc.models.pretrain import load_pretrained, pretrained_state

NAME = "regnetx_004"


@pytest.mark.parametrize("c3", [True, False])
def test_levels_are_strides_8_16_32_with_the_stride_4_c2_before(c3):
    bb = ImageBackbone(NAME, None, (64, 176), c3=c3)
    assert bb.out_channels == ([64, 160, 384] if c3 else [160, 384]) and bb.c2_channels == 32
    c2, *levels = bb(torch.randn(2, 3, 64, 176), with_c2=True)
    assert c2.shape == (2, 32, 16, 44)
    sizes = [(8, 22), (4, 11), (2, 6)] if c3 else [(4, 11), (2, 6)]
    assert [tuple(f.shape) for f in levels] == [(2, c, *hw) for c, hw in zip(bb.out_channels, sizes)]
    assert [tuple(f.shape) for f in bb(torch.randn(2, 3, 64, 176))] == [tuple(f.shape) for f in levels]


def test_timm_imagenet_weights_load_exactly_and_other_weights_are_refused(tmp_path):
    import timm
    import torchvision

    torch.manual_seed(0)
    full = timm.create_model(NAME, pretrained=False)  # timm's ImageNet file has this layout, classifier included
    torch.save(full.state_dict(), tmp_path / "regnet.pth")
    bb = ImageBackbone(NAME, str(tmp_path / "regnet.pth"), (64, 176), c3=True)
    src = full.state_dict()
    own = bb.net.state_dict()
    assert own and all(torch.equal(v, src[k]) for k, v in own.items())
    assert set(src) - set(own) == {"head.fc.weight", "head.fc.bias"}
    torch.save(torchvision.models.resnet18().state_dict(), tmp_path / "resnet18.pth")
    with pytest.raises(ValueError, match=r"does not fit the regnetx_004 backbone:\n  \d+ missing:\n    stem\.conv\.weight"):
        ImageBackbone(NAME, str(tmp_path / "resnet18.pth"), (64, 176))
    with pytest.raises(ValueError, match="timm has no such RegNet"):
        ImageBackbone("regnetx_999", None, (64, 176))


def test_channels_last_regnet_is_the_same_function_and_gradient():
    torch.manual_seed(0)
    plain = ImageBackbone(NAME, None, (64, 176), c3=True).double()
    nhwc = ImageBackbone(NAME, None, (64, 176), c3=True, channels_last=True).double()
    nhwc.load_state_dict(plain.state_dict())
    assert nhwc.net.stem.conv.weight.is_contiguous(memory_format=torch.channels_last)
    x = torch.randn(2, 3, 64, 176, dtype=torch.float64)
    grads = []
    for m in (plain, nhwc):
        out = m(x)
        sum((f * (i + 1)).square().mean() for i, f in enumerate(out)).backward()
        grads.append((out, {n: p.grad.contiguous() for n, p in m.named_parameters()}))
    for a, b in zip(grads[0][0], grads[1][0]):
        torch.testing.assert_close(b, a, rtol=1e-10, atol=1e-10)
    for n, g in grads[0][1].items():
        torch.testing.assert_close(grads[1][1][n], g, rtol=1e-8, atol=1e-10, msg=n)


def _cfg(backbone=NAME):
    cfg = load_config("tiny")
    s = dataclasses.replace(cfg.student, backbone=backbone, image_size=(32, 88), neck_channels=16, neck_stride=8,
                            context_channels=8, decoder_channels=8, decoder_blocks=2)
    t = dataclasses.replace(cfg.teacher, lidar_channels=8, fusion_channels=8)
    p = dataclasses.replace(cfg.pretrain, steps=4, batch_size=2, checkpoint_every=2, warmup_iters=1, head_channels=8)
    return dataclasses.replace(cfg, student=s, teacher=t, pretrain=p)


def test_a_regnet_pretraining_loads_into_the_student_and_the_teacher_and_a_resnet_refuses_it(tiny_world, tmp_path):
    from radocc.data.index import load_index
    from radocc.engine.pretrain import pretrain
    from radocc.engine.run import load_pretrained_parts

    cfg = _cfg()
    ckpt = pretrain(cfg, load_index(tiny_world / "index.json"), tmp_path / "pre", progress=False)
    _, state = pretrained_state(ckpt)  # its backbone + neck
    assert any(k.startswith("backbone.net.s4.") for k in state)
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, pretrained=str(ckpt)),
                              teacher=dataclasses.replace(cfg.teacher, pretrained=str(ckpt)))
    student, teacher = CameraStudent(cfg), FusionTeacher(cfg)
    load_pretrained_parts(student, cfg, "baseline")
    load_pretrained_parts(teacher, cfg, "teacher")
    for k, v in state.items():
        assert torch.equal(student.state_dict()[k], v), k
        assert torch.equal(teacher.camera.state_dict()[k], v), k
    resnet = build_student(_cfg("resnet18"))
    with pytest.raises(ValueError, match=r"missing:\n    backbone\.stem"):
        load_pretrained(resnet, ckpt)
