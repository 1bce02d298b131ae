"""``radocc pretrain``: labels from the instance maps, resume, loading into the student and the
teacher, and the refusals of the [regime] issue's bad-input list."""
import dataclasses

import lightning as L
import numpy as np
import pytest
import torch

from radocc.data.index import load_index
from radocc.data.pretrain import ImageSegDataset, check_pretrain_labels, pixel_classes
from radocc.engine.pretrain import cosine_factor, evaluate_pretrain, pretrain, pretrain_loss
from radocc.ops.depth import patch_depth_bins
from radocc.engine.run import load_pretrained_parts
from radocc.models import CameraStudent, FusionTeacher, load_config
from radocc.models.pretrain import load_pretrained


def _cfg(**pre):
    cfg = load_config("tiny")
    s = dataclasses.replace(cfg.student, image_size=(32, 88), neck_channels=16, context_channels=8, decoder_channels=8,
                            decoder_blocks=2)
    t = dataclasses.replace(cfg.teacher, lidar_channels=8, fusion_channels=8)
    p = dataclasses.replace(cfg.pretrain, steps=4, batch_size=2, checkpoint_every=2, warmup_iters=1, head_channels=8, **pre)
    return dataclasses.replace(cfg, student=s, teacher=t, pretrain=p)


@pytest.fixture(scope="module")
def index(tiny_world):
    return load_index(tiny_world / "index.json")


@pytest.fixture(scope="module")
def pretrained(index, tmp_path_factory):
    return pretrain(_cfg(depth_weight=0.1), index, tmp_path_factory.mktemp("pretrain"), progress=False)


def _state(ckpt):
    return {k: v for k, v in torch.load(ckpt, weights_only=True)["state_dict"].items() if k.startswith("model.")}


def test_pixel_classes_are_the_occ3d_class_and_sky_is_its_own():
    inst = np.array([[-1, 3 * 32 + 4, 5], [16, 7 * 32 + 16, -1]], np.int32)
    assert pixel_classes(inst, sky=17).tolist() == [[17, 4, 5], [16, 16, 17]]


def test_labels_at_the_stored_size_equal_the_maps(index):
    rec = index["splits"]["train"][0]
    h, w = rec["cams"]["CAM_FRONT"]["height"], rec["cams"]["CAM_FRONT"]["width"]
    ds = ImageSegDataset(index, "train", (h, w), depth=True)
    item = ds[1]  # sample 0, CAM_FRONT (CAMERA_NAMES order)
    from radocc.data.cameras import CAMERA_NAMES
    from radocc.data.pretrain import label_paths

    inst, dep = label_paths(ds.root, rec, CAMERA_NAMES[1])
    assert torch.equal(item["classes"], torch.from_numpy(pixel_classes(np.load(inst), 17)))
    assert torch.equal(item["depth"], torch.from_numpy(np.load(dep).astype(np.float32)))
    assert item["image"].shape == (3, h, w)


def test_augmented_labels_ignore_pixels_from_outside_the_image(index):
    ds = ImageSegDataset(index, "train", (32, 88), train=True, seed=3)
    cls = torch.stack([ds[(0, i)]["classes"] for i in range(6)])
    assert (cls == -1).any()  # rotation and scale pull pixels from outside the stored image
    assert set(torch.unique(cls).tolist()) <= set(range(-1, 18)) and (cls == 17).any() and (cls < 17).any()
    assert torch.equal(ds[(0, 2)]["classes"], ds[(0, 2)]["classes"])  # reproducible
    assert not torch.equal(ds[(0, 2)]["classes"], ds[(1, 2)]["classes"])  # a new draw each epoch


def test_pretrain_loss_by_hand():
    logits = torch.tensor([[[[2.0, 0.0]], [[0.0, 1.0]]]])  # (1, 2 classes, 1, 2)
    batch = {"classes": torch.tensor([[[0, -1]]]), "depth": torch.tensor([[[10.0, 100.0]]])}
    out = {"logits": logits, "log_depth": torch.tensor([[[np.log(5.0), 0.0]]])}
    got = pretrain_loss(out, batch, (1.0, 45.0), 0.5)
    assert got["loss_seg"].item() == pytest.approx(np.log(1 + np.exp(-2.0)))  # the ignored pixel is left out
    assert got["loss_depth"].item() == pytest.approx(0.5 * np.log(2.0))  # only the 10 m pixel is in range
    assert cosine_factor(0, 10, 100) == pytest.approx(0.1) and cosine_factor(100, 10, 100) == pytest.approx(0.0)


def test_interrupted_pretraining_resumes_to_the_same_weights(index, pretrained, tmp_path):
    class Stop(L.Callback):
        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            if trainer.global_step == 2:
                raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError, match="interrupted"):
        pretrain(_cfg(depth_weight=0.1), index, tmp_path, progress=False, callbacks=[Stop()])
    assert torch.load(tmp_path / "last.ckpt", weights_only=True)["global_step"] == 2
    resumed = pretrain(_cfg(depth_weight=0.1), index, tmp_path, resume=True, progress=False)
    a, b = _state(pretrained), _state(resumed)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], _state_init()[k]) for k in a if k in _state_init())


def _state_init():
    from radocc.models.pretrain import SegmentationNet

    torch.manual_seed(0)
    return {f"model.{k}": v for k, v in SegmentationNet(_cfg(depth_weight=0.1), depth=True).state_dict().items()}


def test_student_and_teacher_start_from_the_pretrained_backbone(pretrained):
    cfg = _cfg()
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, pretrained=str(pretrained)),
                              teacher=dataclasses.replace(cfg.teacher, pretrained=str(pretrained)))
    ref = _state(pretrained)
    student, teacher = CameraStudent(cfg), FusionTeacher(cfg)
    load_pretrained_parts(student, cfg, "baseline")
    load_pretrained_parts(teacher, cfg, "teacher")
    for k, v in ref.items():
        name = k[len("model."):]
        if name.startswith(("backbone.", "neck.")):
            assert torch.equal(student.state_dict()[name], v), name
            assert torch.equal(teacher.camera.state_dict()[name], v), name
    assert not any(k.startswith("model.head") and k[len("model."):] in student.state_dict() for k in ref)


def test_the_tpv_student_starts_from_the_same_pretraining(pretrained):
    """The sparse track's student has the dense one's backbone + neck: one pretraining serves both."""
    from radocc.models import TPVStudent
    from radocc.models.config import TPVConfig

    cfg = _cfg()
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, kind="tpv", pretrained=str(pretrained)),
                              tpv=TPVConfig(channels=8, heads=2, layers=1, downsample=4, pillar_points=2, points=2,
                                            hybrid_points=0, ffn_channels=8, hidden_channels=8))
    tpv = TPVStudent(cfg)
    load_pretrained_parts(tpv, cfg, "baseline")
    ref = {k[len("model."):]: v for k, v in _state(pretrained).items() if k.startswith(("model.backbone.", "model.neck."))}
    assert ref and all(torch.equal(tpv.state_dict()[k], v) for k, v in ref.items())


def test_backbone_mismatch_is_refused_with_the_differing_keys(pretrained):
    cfg = _cfg()
    wide = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, neck_channels=24))
    with pytest.raises(ValueError, match=r"10 shape mismatch:\n    neck\.lat4\.weight: checkpoint \(16, 256, 1, 1\) vs student \(24, 256, 1, 1\)"):
        load_pretrained(CameraStudent(wide), pretrained)
    other = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, backbone="resnet34"))
    with pytest.raises(ValueError, match=r"missing:\n    backbone\.stem"):
        load_pretrained(CameraStudent(other), pretrained)


def test_a_training_checkpoint_is_not_a_pretraining_one(tmp_path):
    torch.save({"state_dict": {}, "hyper_parameters": {"stage": "baseline", "config": {}}}, tmp_path / "x.ckpt")
    with pytest.raises(ValueError, match="not a `radocc pretrain` checkpoint"):
        load_pretrained(CameraStudent(_cfg()), tmp_path / "x.ckpt")


def test_a_world_without_instance_maps_is_refused_and_nothing_is_written(index, tmp_path):
    bare = dict(index, dataroot=str(tmp_path / "bare"))
    with pytest.raises(FileNotFoundError, match="radocc synth"):
        check_pretrain_labels(bare)
    with pytest.raises(FileNotFoundError, match="instances/CAM_"):
        pretrain(_cfg(), bare, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_evaluation_counts_every_labelled_pixel(index, pretrained):
    res = evaluate_pretrain(pretrained, index, "val", progress=False)
    assert res["images"] == 6 * len(index["splits"]["val"])
    assert 0 <= res["miou"] <= 100 and 0 <= res["pixel_acc"] <= 100


# --- the lift depth head ([pretrain] lift_depth_weight) -------------------------------------------------------------


def _lcfg(**pre):
    """The tiny test config with a lift depth head: a depth branch of one block, lift_depth_weight 1 unless given."""
    cfg = _cfg(**{"lift_depth_weight": 1.0, **pre})
    return dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, depth_blocks=1))


def test_the_lift_depth_loss_is_the_students_depth_loss_and_training_lowers_it():
    from radocc.engine.module import depth_loss
    from radocc.models.pretrain import SegmentationNet

    cfg = _lcfg(lift_depth_weight=2.0)
    s = cfg.student
    torch.manual_seed(0)
    net = SegmentationNet(cfg, lift_depth=True)
    images = torch.randn(2, 3, *s.image_size)
    depth = torch.linspace(2.0, 30.0, s.image_size[1]).expand(2, *s.image_size).clone()
    depth[:, :16] = float("inf")  # the sky over the top row of patches: no target there
    batch = {"classes": torch.zeros(2, *s.image_size, dtype=torch.long), "depth": depth}
    out = net(images)
    assert out["lift_depth"].shape == (2, len(torch.arange(s.depth_min, s.depth_max, s.depth_step)), 2, 6)
    assert torch.allclose(out["lift_depth"].sum(1), torch.ones(2, 2, 6))
    got = pretrain_loss(out, batch, (s.depth_min, s.depth_max), 0.0, 2.0, s.depth_step)
    bins = patch_depth_bins(depth, (2, 6), s.depth_min, s.depth_max, s.depth_step)
    assert (bins[:, 0] == -1).all() and (bins[:, 1] >= 0).all()  # the top row of patches holds sky only
    assert torch.allclose(got["loss_lift_depth"], 2.0 * depth_loss(out["lift_depth"][:, None], bins[:, None]))
    assert torch.allclose(got["loss"], got["loss_seg"] + got["loss_lift_depth"])
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    first = float(got["loss_lift_depth"])
    for _ in range(15):
        loss = pretrain_loss(net(images), batch, (s.depth_min, s.depth_max), 0.0, 2.0, s.depth_step)["loss_lift_depth"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.8 * first


@pytest.fixture(scope="module")
def lift_pretrained(index, tmp_path_factory):
    return pretrain(_lcfg(), index, tmp_path_factory.mktemp("pretrain_lift"), progress=False)


def test_students_and_the_teacher_start_their_lift_from_a_lift_pretraining(index, lift_pretrained):
    """The checkpoint's lift loads key for key into the student's and the teacher's camera branch's ``view``,
    and the student's depth on an image is the pretraining net's; the sparse-track student, which has no
    lift, takes the backbone + neck alone; a plain pretraining leaves the student's lift as it was."""
    from radocc.models import TPVStudent
    from radocc.models.config import TPVConfig
    from radocc.models.pretrain import SegmentationNet, pretrained_state

    config, full = pretrained_state(lift_pretrained, parts=None)
    assert config["pretrain"]["lift_depth_weight"] == 1.0
    ref = {k: v for k, v in full.items() if k.startswith("view.")}
    assert any(k.startswith("view.depth_branch.") for k in ref) and "view.net.weight" in ref
    cfg = _lcfg(lift_depth_weight=0.0)
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, pretrained=str(lift_pretrained)),
                              teacher=dataclasses.replace(cfg.teacher, pretrained=str(lift_pretrained)))
    torch.manual_seed(1)
    student, teacher = CameraStudent(cfg), FusionTeacher(cfg)
    load_pretrained_parts(student, cfg, "baseline")
    load_pretrained_parts(teacher, cfg, "teacher")
    for name, v in ref.items():
        assert torch.equal(student.state_dict()[name], v), name
        assert torch.equal(teacher.camera.state_dict()[name], v), name
    net = SegmentationNet(_lcfg(), lift_depth=True)
    net.load_state_dict(full)
    item = ImageSegDataset(index, "val", tuple(cfg.student.image_size))[0]
    student.eval(), net.eval()
    eye = torch.eye(4)[None, None].expand(1, 6, 4, 4)
    with torch.no_grad():
        images = item["image"][None, None].expand(1, 6, *item["image"].shape)
        got = student(images, torch.eye(3).expand(1, 6, 3, 3) * 50 + torch.diag(torch.tensor([0.0, 0.0, -49.0])),
                      eye, torch.eye(3).expand(1, 6, 3, 3), torch.eye(4)[None])["depth"][0, 0]
        want = net(item["image"][None])["lift_depth"][0]
    assert torch.allclose(got, want, atol=1e-6)
    tcfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, kind="tpv"),
                               tpv=TPVConfig(channels=8, heads=2, layers=1, downsample=4, pillar_points=2, points=2,
                                             hybrid_points=0, ffn_channels=8, hidden_channels=8))
    tpv = TPVStudent(tcfg)
    load_pretrained_parts(tpv, tcfg, "baseline")
    assert all(torch.equal(tpv.state_dict()[k], v) for k, v in full.items() if k.startswith(("backbone.", "neck.")))
    res = evaluate_pretrain(lift_pretrained, index, "val", progress=False)
    assert 0 <= res["lift_depth_within_1m"] <= 100 and res["lift_depth_pixels"] > 0


def test_a_plain_pretraining_leaves_the_lift_alone(pretrained):
    cfg = _cfg()
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, pretrained=str(pretrained)))
    torch.manual_seed(2)
    student = CameraStudent(cfg)
    before = {k: v.clone() for k, v in student.state_dict().items() if k.startswith("view.")}
    load_pretrained_parts(student, cfg, "baseline")
    assert before and all(torch.equal(student.state_dict()[k], v) for k, v in before.items())


def test_a_lift_pretraining_into_a_student_with_another_lift_is_refused(lift_pretrained):
    cfg = _lcfg()
    deeper = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, depth_blocks=cfg.student.depth_blocks + 1))
    with pytest.raises(ValueError, match=r"backbone and lift do not match the student's .*\n  \d+ missing:\n    view\.depth_branch"):
        load_pretrained(CameraStudent(deeper), lift_pretrained)


@pytest.mark.parametrize("field", ["stereo", "camera_aware"])
def test_a_lift_that_needs_more_than_one_image_is_refused_before_anything_is_written(index, tmp_path, field):
    cfg = _lcfg()
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, **{field: True}))
    with pytest.raises(ValueError, match="single images: not with \\[student\\] stereo or camera_aware"):
        pretrain(cfg, index, tmp_path / "out", progress=False)
    with pytest.raises(ValueError, match="must be >= 0"):
        pretrain(_lcfg(lift_depth_weight=-1.0), index, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_the_lift_fields_enter_the_pretraining_hash_only_with_a_lift_head(tmp_path):
    from radocc.commands.ablate import pretrain_config
    from radocc.models import load_config

    base = load_config("study")
    plain, lift = {"pretrain": True}, {"pretrain": {"lift_depth_weight": 1.0}}
    deeper = {"student": {"depth_blocks": base.student.depth_blocks + 1}}
    assert pretrain_config(base, plain)[1] == pretrain_config(base, dict(plain, **deeper))[1]
    assert pretrain_config(base, lift)[1] != pretrain_config(base, dict(lift, **deeper))[1]
    assert pretrain_config(base, lift)[1] != pretrain_config(base, plain)[1]
    # the field's default stays out of the hash: pretrainings cached before it was added keep their folders
    assert pretrain_config(base, {"pretrain": {"lift_depth_weight": 0.0}})[1] == pretrain_config(base, plain)[1]
