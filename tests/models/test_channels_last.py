"""[student] channels_last: the backbone and neck in the NHWC memory format compute the same function (float64:
same logits and gradients), hand on NCHW-contiguous features, and load the same weights both ways."""
import dataclasses

import pytest
import torch

from radocc.models import build_student, load_config
from radocc.models.layers import ImageBackbone


def _students():
    cfg = load_config("tiny")
    s = dataclasses.replace(cfg.student, backbone="resnet18", neck_stride=8)
    torch.manual_seed(0)
    plain = build_student(dataclasses.replace(cfg, student=s)).double()
    nhwc = build_student(dataclasses.replace(cfg, student=dataclasses.replace(s, channels_last=True))).double()
    nhwc.load_state_dict(plain.state_dict())  # the same weights, whatever their memory format
    return cfg, plain, nhwc


def test_channels_last_is_the_same_function_and_gradient():
    from radocc.data.cameras import nuscenes_rig

    cfg, plain, nhwc = _students()
    assert nhwc.backbone.stem[0].weight.is_contiguous(memory_format=torch.channels_last)
    assert not plain.backbone.stem[0].weight.is_contiguous(memory_format=torch.channels_last)
    h, w = cfg.student.image_size
    K, T = nuscenes_rig(h, w)
    torch.manual_seed(1)
    inp = dict(images=torch.randn(1, 6, 3, h, w, dtype=torch.float64), K=K[None].double(), cam2ego=T[None].double(),
               img_aug=torch.eye(3, dtype=torch.float64).expand(1, 6, 3, 3).clone(), bda=torch.eye(4, dtype=torch.float64)[None])
    feats = nhwc.features(inp["images"])
    assert feats.is_contiguous()  # the lift gets NCHW features
    torch.testing.assert_close(feats, plain.features(inp["images"]), rtol=1e-10, atol=1e-10)
    outs = []
    for m in (plain, nhwc):
        m.train()
        logits = m(**inp)["logits"]
        logits.square().mean().backward()
        outs.append((logits.detach(), {n: p.grad for n, p in m.named_parameters() if p.grad is not None}))
    torch.testing.assert_close(outs[1][0], outs[0][0], rtol=1e-9, atol=1e-10)
    assert outs[0][1].keys() == outs[1][1].keys()
    for name, g in outs[0][1].items():
        torch.testing.assert_close(outs[1][1][name].contiguous(), g, rtol=1e-8, atol=1e-10, msg=name)
    plain.load_state_dict(nhwc.state_dict())  # and back


def test_channels_last_is_refused_for_a_non_resnet_backbone():
    with pytest.raises(ValueError, match="channels_last is implemented for ResNet"):
        ImageBackbone("swin_tiny_patch4_window7_224", None, (224, 224), channels_last=True)
