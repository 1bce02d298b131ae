"""ImageNet-style backbone weights by path ([student] backbone_weights): loaded strictly, refused with
the differing keys listed; and `radocc export --ckpt` on a radocc checkpoint."""
import argparse
import dataclasses

import pytest
import torch

from radocc.models.layers import ImageBackbone


def _torchvision(name: str, seed: int, **kw) -> dict:
    import torchvision

    torch.manual_seed(seed)
    return getattr(torchvision.models, name)(weights=None, **kw).state_dict()


def test_resnet_weights_load_exactly_and_the_classifier_is_ignored(tmp_path):
    state = _torchvision("resnet18", 3, num_classes=10)  # a classifier of another size: not used, not checked
    state = {k: v for k, v in state.items() if not k.endswith("num_batches_tracked")}  # as torchvision's ImageNet files
    torch.save(state, tmp_path / "r18.pth")
    bb = ImageBackbone("resnet18", str(tmp_path / "r18.pth"), (64, 96))
    assert torch.equal(bb.stem[0].weight, state["conv1.weight"])
    assert torch.equal(bb.c5[1].conv2.weight, state["layer4.1.conv2.weight"])
    assert torch.equal(bb.stem[1].running_var, state["bn1.running_var"])
    # wrapped as mmdet / Lightning checkpoints wrap them
    torch.save({"state_dict": state}, tmp_path / "wrapped.pth")
    assert torch.equal(ImageBackbone("resnet18", str(tmp_path / "wrapped.pth"), (64, 96)).c4[0].conv1.weight,
                       state["layer3.0.conv1.weight"])


def test_weights_of_another_backbone_are_refused_listing_keys_and_shapes(tmp_path):
    torch.save(_torchvision("resnet50", 0), tmp_path / "r50.pth")
    with pytest.raises(ValueError, match=r"does not fit the resnet18 backbone") as err:
        ImageBackbone("resnet18", str(tmp_path / "r50.pth"), (64, 96))
    text = str(err.value)
    assert "shape mismatch" in text
    assert "layer1.0.conv1.weight: checkpoint (64, 64, 1, 1) vs resnet18 (64, 64, 3, 3)" in text
    assert "unexpected" in text and "layer1.0.conv3.weight" in text
    state = _torchvision("resnet18", 0)
    del state["layer2.0.downsample.0.weight"]
    torch.save(state, tmp_path / "short.pth")
    with pytest.raises(ValueError, match=r"1 missing:\n    layer2.0.downsample.0.weight"):
        ImageBackbone("resnet18", str(tmp_path / "short.pth"), (64, 96))
    with pytest.raises(FileNotFoundError, match="downloads nothing"):
        ImageBackbone("resnet18", str(tmp_path / "absent.pth"), (64, 96))


def test_swin_weights_in_timm_layout_load_into_the_features_net(tmp_path):
    import timm
    from safetensors.torch import save_file

    torch.manual_seed(0)
    name, size = "swin_tiny_patch4_window7_224", (64, 96)
    full = timm.create_model(name, pretrained=False, img_size=size).state_dict()
    save_file(full, str(tmp_path / "swin.safetensors"))  # timm's Hugging Face files are safetensors
    bb = ImageBackbone(name, str(tmp_path / "swin.safetensors"), size)
    got = bb.net.state_dict()
    assert torch.equal(got["patch_embed.proj.weight"], full["patch_embed.proj.weight"])
    assert torch.equal(got["layers_3.blocks.1.mlp.fc2.weight"], full["layers.3.blocks.1.mlp.fc2.weight"])
    assert all(torch.equal(v, full[k.replace("layers_", "layers.", 1)] if k not in full else full[k]) for k, v in got.items())
    bad = dict(full, **{"layers.2.blocks.0.mlp.fc1.weight": torch.zeros(3, 3)})
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match=r"layers.2.blocks.0.mlp.fc1.weight: checkpoint \(3, 3\)"):
        ImageBackbone(name, str(tmp_path / "bad.pth"), size)


def _small_cfg():
    from radocc.models import load_config
    from radocc.models.config import GridConfig

    cfg = load_config("tiny")
    s = dataclasses.replace(cfg.student, image_size=(64, 96), neck_channels=16, context_channels=8, decoder_channels=8,
                            decoder_blocks=2)
    grid = GridConfig(lower=(-8.0, -8.0, -1.0), upper=(8.0, 8.0, 2.2), voxel_size=(0.8, 0.8, 0.8))
    return dataclasses.replace(cfg, grid=grid, student=s)


def test_export_takes_a_radocc_checkpoint_with_its_own_config(tmp_path):
    from radocc.commands.export import _student
    from radocc.models import build_student

    cfg = _small_cfg()
    torch.manual_seed(1)
    trained = build_student(cfg)
    state = {f"model.{k}": v for k, v in trained.state_dict().items()}
    for stage in ("distill", "teacher"):
        torch.save({"hyper_parameters": {"config": dataclasses.asdict(cfg), "stage": stage}, "state_dict": state},
                   tmp_path / f"{stage}.ckpt")
    student, got_cfg = _student(argparse.Namespace(ckpt=str(tmp_path / "distill.ckpt"), config=None))
    assert tuple(got_cfg.student.image_size) == (64, 96)
    assert all(torch.equal(v, trained.state_dict()[k]) for k, v in student.state_dict().items())
    with pytest.raises(ValueError, match="a teacher checkpoint"):
        _student(argparse.Namespace(ckpt=str(tmp_path / "teacher.ckpt"), config=None))
    with pytest.raises(ValueError, match="--config is needed"):
        _student(argparse.Namespace(ckpt=None, config=None))


def test_a_student_of_the_other_kind_is_refused_by_its_config_or_its_keys():
    from radocc.engine.run import load_state
    from radocc.models import build_student

    cfg = _small_cfg()
    model = build_student(cfg)
    tpv = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, kind="tpv"))
    with pytest.raises(ValueError, match=r'x.ckpt holds a TPV \(sparse-track\) student\'s weights; .* kind = "tpv"'):
        load_state(model, model.state_dict(), cfg, "student", "x.ckpt", state_cfg=tpv)  # the config says, not the keys
    with pytest.raises(ValueError, match=r"holds a TPV \(sparse-track\) student's weights"):
        load_state(model, {"queries.bev": torch.zeros(1)}, cfg, "student", "plain.pth")  # a plain state dict: its keys
    load_state(model, {k: v.clone() for k, v in model.state_dict().items()}, cfg, "student", "same.ckpt", state_cfg=cfg)
