import dataclasses

import pytest
import torch

from radocc.models import CameraStudent, FusionTeacher, load_config
from radocc.models.config import GridConfig
from radocc.ops import VoxelGrid
from radocc.ops.voxel_pool import frustum_points, warp_volume
from radocc.data.cameras import nuscenes_rig

SMALL_GRID = GridConfig(lower=(-8.0, -8.0, -1.0), upper=(8.0, 8.0, 2.2), voxel_size=(0.8, 0.8, 0.8))


def _small(preset, **student):
    cfg = load_config(preset)
    s = dataclasses.replace(cfg.student, image_size=(64, 96), neck_channels=16, context_channels=8,
                            decoder_channels=8, decoder_blocks=2, **student)
    t = dataclasses.replace(cfg.teacher, lidar_channels=8, fusion_channels=8)
    return dataclasses.replace(cfg, grid=SMALL_GRID, student=s, teacher=t)


def _inputs(b=1, h=64, w=96, history=0):
    K, T = nuscenes_rig(h, w)
    args = dict(images=torch.randn(b, 6, 3, h, w), K=K[None].repeat(b, 1, 1, 1), cam2ego=T[None].repeat(b, 1, 1, 1),
                img_aug=torch.eye(3).expand(b, 6, 3, 3).clone(), bda=torch.eye(4).expand(b, 4, 4).clone())
    if history:
        args["history_images"] = torch.randn(b, history, 6, 3, h, w)
        args["history_poses"] = torch.eye(4).expand(b, history, 4, 4).clone()
    return args


def _points(n=2000, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(n, 5, generator=g) * torch.tensor([16.0, 16.0, 3.0, 255.0, 0.0]) - torch.tensor([8.0, 8.0, 1.0, 0.0, 0.0])
    return p


@pytest.mark.parametrize("preset", ["tiny", "study", "r50", "swinb"])
def test_every_preset_builds_and_gives_logits_of_the_grid(preset):
    cfg = _small(preset, history=0)
    st = CameraStudent(cfg).eval()
    with torch.no_grad():
        out = st(**_inputs())
    X, Y, Z = SMALL_GRID.build().shape
    assert out["logits"].shape == (1, 18, X, Y, Z) and out["features"].shape[2:] == (X, Y, Z)
    te = FusionTeacher(cfg).eval()
    with torch.no_grad():
        tout = te([_points()], **_inputs())
    assert tout["logits"].shape == (1, 18, X, Y, Z)


def test_a_teacher_sees_a_larger_batch_at_its_own_camera_size():
    # a 32 x 48 teacher given a student's 64 x 96 batch: exactly its output on the images loaded at
    # 32 x 48 (each 2 x 2 block averaged, the pixel transform halved), history frames too
    cfg = _small("tiny", history=1)
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, image_size=(32, 48)))
    torch.manual_seed(0)
    te = FusionTeacher(cfg).eval()
    big = _inputs(h=64, w=96, history=1)
    small = dict(big, images=big["images"].reshape(1, 6, 3, 32, 2, 48, 2).mean((-3, -1)),
                 history_images=big["history_images"].reshape(1, 1, 6, 3, 32, 2, 48, 2).mean((-3, -1)),
                 img_aug=torch.diag(torch.tensor([0.5, 0.5, 1.0])) @ big["img_aug"])
    with torch.no_grad():
        a, b = te([_points()], **big), te([_points()], **small)
    assert torch.allclose(a["logits"], b["logits"], atol=1e-5) and torch.allclose(a["features"], b["features"], atol=1e-5)


@pytest.mark.parametrize("decoder", ["ssc", "bev", "bev_unet"])
def test_gradients_reach_every_trainable_parameter(decoder):
    cfg = _small("tiny", history=1, decoder=decoder)
    st = CameraStudent(cfg)
    out = st(**_inputs(b=2, history=1))
    (out["logits"].square().mean() + out["depth"].mean()).backward()
    dead = [n for n, p in st.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert dead == []
    te = FusionTeacher(cfg)
    te([_points(seed=1), _points(seed=2)], **_inputs(b=2, history=1))["logits"].square().mean().backward()
    dead = [n for n, p in te.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert dead == []
    lidar_only = FusionTeacher(dataclasses.replace(cfg, teacher=dataclasses.replace(cfg.teacher, use_camera=False)))
    assert lidar_only([_points()])["logits"].shape[1] == 18


def test_bev_unet_decoder_reaches_far_and_starts_at_the_free_prior():
    """An impulse in one voxel moves the bev_unet decoder's logits 12 voxels away (its strides 2 and 4);
    ssc's four 3x3x3 convs reach 3 voxels. Untrained, both predict p(free) = 0.9 up to the features'
    contribution; an XY size not divisible by 4 is refused."""
    from radocc.models.layers import build_decoder

    torch.manual_seed(0)
    x = torch.zeros(1, 8, 40, 40, 4)
    spike = x.clone()
    spike[0, :, 20, 20, 1] = 5.0
    for kind, reach in (("bev_unet", 12), ("ssc", 3)):
        dec = build_decoder(kind, 8, 8, 3, 18, 4).eval()
        with torch.no_grad():
            d = (dec(spike) - dec(x)).abs().amax(dim=(1, 4))[0]
        moved = torch.nonzero(d > 1e-6)
        assert (moved - 20).abs().amax() >= reach
        if kind == "ssc":
            assert (moved - 20).abs().amax() <= 4
    dec = build_decoder("bev_unet", 8, 8, 3, 18, 4)
    p_free = dec.head.bias.detach().view(18, 4)[:, 0].softmax(0)[-1]
    assert abs(float(p_free) - 0.9) < 1e-6
    with pytest.raises(ValueError, match="divisible by 4"):
        dec(torch.zeros(1, 8, 42, 40, 4))


def test_student_forward_never_touches_lidar():
    cfg = _small("tiny")
    st = CameraStudent(cfg).eval()

    class NoLidar(dict):
        def __getitem__(self, k):
            if k in ("points", "lidarseg_points"):
                raise AssertionError("the student read LiDAR")
            return super().__getitem__(k)

    batch = NoLidar(_inputs(), points=[_points()])
    with torch.no_grad():
        st(**{k: batch[k] for k in ("images", "K", "cam2ego", "img_aug", "bda")})
    import inspect

    assert "points" not in inspect.signature(CameraStudent.forward).parameters


def test_history_changes_the_output_and_zero_motion_warps_to_itself():
    cfg = _small("tiny", history=2)
    torch.manual_seed(0)
    st = CameraStudent(cfg).eval()
    a = _inputs(history=2)
    with torch.no_grad():
        o1 = st(**a)["logits"]
        b = dict(a, history_images=a["history_images"] * 0.0 + torch.randn_like(a["history_images"]))
        o2 = st(**b)["logits"]
    assert (o1 - o2).abs().max() > 1e-4
    grid = VoxelGrid.from_shape((6, 5, 4), (-1.5, -1.0, -1.0), 0.5)
    vol = torch.randn(2, 3, 6, 5, 4)
    assert torch.allclose(warp_volume(vol, torch.eye(4).expand(2, 4, 4), grid), vol, atol=1e-6)
    # a 1-voxel shift in x moves the content by one voxel
    T = torch.eye(4)
    T[0, 3] = 0.5
    shifted = warp_volume(vol, T[None].expand(2, 4, 4), grid)
    assert torch.allclose(shifted[:, :, 1:], vol[:, :, :-1], atol=1e-5)


def test_frustum_points_lie_on_the_pixel_rays_at_their_depth():
    K, T = nuscenes_rig(64, 96)
    pts = frustum_points(K[None], T[None], torch.eye(3).expand(1, 6, 3, 3), torch.eye(4)[None], (4, 6), (64, 96),
                         torch.tensor([2.0, 10.0]))
    # camera-frame z of every point equals its bin's depth
    e2c = torch.linalg.inv(T)
    pc = torch.einsum("nij,ndhwj->ndhwi", e2c[:, :3, :3], pts[0]) + e2c[:, None, None, None, :3, 3]
    assert torch.allclose(pc[:, 0, ..., 2], torch.tensor(2.0), atol=1e-4)
    assert torch.allclose(pc[:, 1, ..., 2], torch.tensor(10.0), atol=1e-4)


def test_configs_refuse_unknown_and_mistyped_fields(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[student]\nbackbon = "resnet18"\n')
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['backbon'\]"):
        load_config(bad)
    bad.write_text('[student]\nhistory = "three"\n')
    with pytest.raises(ValueError, match="history: expected an integer"):
        load_config(bad)
    bad.write_text('[grid]\nvoxel_size = [0.4, 0.4]\n')
    with pytest.raises(ValueError, match="voxel_size: expected a list of 3"):
        load_config(bad)
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "none.toml")
    with pytest.raises(FileNotFoundError, match="weights not found"):
        CameraStudent(dataclasses.replace(_small("tiny"), student=dataclasses.replace(_small("tiny").student, backbone_weights="/nope.pth")))


@pytest.mark.parametrize("lift_upsample,neck_stride,lift", [(1, 16, {}), (2, 16, {}), (1, 8, {}),
                                                            (1, 8, {"depth_blocks": 1, "lift_evidence": True}),
                                                            (1, 8, {"depth_blocks": 1, "depth_aspp": True}),
                                                            (1, 8, {"depth_blocks": 1, "camera_aware": True})])
def test_onnx_and_pt2_exports_equal_pytorch_without_deprecation_warnings(tmp_path, lift_upsample, neck_stride, lift):
    import warnings

    import numpy as np
    import onnx
    import onnxruntime as ort

    from radocc.models.export import export_student

    cfg = _small("tiny", lift_upsample=lift_upsample, neck_stride=neck_stride, **lift)
    torch.manual_seed(0)
    st = CameraStudent(cfg).eval()
    if st.view.depth_branch is not None:  # a trained branch: its last layer is no longer zero
        torch.nn.init.normal_(st.view.depth_branch[-1].weight, std=0.3)
    if st.view.camera_aware:  # trained gates
        for gate in (st.view.context_gate, st.view.depth_gate):
            torch.nn.init.normal_(gate.net[-1].weight, std=0.5)
    K, T = nuscenes_rig(64, 96)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)  # the legacy exporters warn; torch.export does not
        warnings.simplefilter("error", FutureWarning)
        path = export_student(st, K, T, tmp_path / "student.onnx")
        pt2 = export_student(st, K, T, tmp_path / "student.pt2", fmt="pt2")
    x = torch.randn(1, 6, 3, 64, 96)
    with torch.no_grad():
        ref = st(x, K[None], T[None], torch.eye(3).expand(1, 6, 3, 3), torch.eye(4)[None])["logits"].numpy()
        out_pt2 = torch.export.load(str(pt2)).module()(x).numpy()
    out = ort.InferenceSession(str(path)).run(None, {"images": x.numpy()})[0]
    assert np.abs(out - ref).max() < 1e-4
    assert np.abs(out_pt2 - ref).max() < 1e-5
    # the exported graph has no LiDAR or teacher input
    assert [i.name for i in onnx.load(str(path)).graph.input] == ["images"]
    with pytest.raises(ValueError, match="format must be 'onnx' or 'pt2'"):
        export_student(st, K, T, tmp_path / "x", fmt="torchscript")


def test_lift_upsample_casts_more_frustum_rays_and_keeps_the_volume():
    cfg = _small("tiny")
    torch.manual_seed(0)
    base = CameraStudent(cfg).eval()
    torch.manual_seed(0)
    up = CameraStudent(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, lift_upsample=4))).eval()
    up.load_state_dict(base.state_dict())  # no new weights: the upsampling is parameter-free
    with torch.no_grad():
        a, b = base(**_inputs()), up(**_inputs())
    assert a["depth"].shape[-2:] == (4, 6) and b["depth"].shape[-2:] == (16, 24)
    assert a["logits"].shape == b["logits"].shape
    # more rays fill more voxels of the lifted volume
    assert int((b["features"].abs().sum(1) > 0).sum()) > int((a["features"].abs().sum(1) > 0).sum())
    with pytest.raises(ValueError, match="lift_upsample"):
        CameraStudent(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, lift_upsample=0)))


def test_stride_8_neck_adds_c3_and_casts_four_times_the_rays():
    import torch.nn.functional as F

    cfg = _small("tiny")
    s16 = CameraStudent(cfg).eval()
    s8 = CameraStudent(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, neck_stride=8))).eval()
    assert not any("lat3" in k for k in s16.state_dict())  # stride-16 checkpoints keep their keys
    assert set(s8.state_dict()) - set(s16.state_dict()) == {"neck.lat3.weight", "neck.lat3.bias"}
    with torch.no_grad():
        assert s8(**_inputs())["depth"].shape[-2:] == (8, 12) and s16(**_inputs())["depth"].shape[-2:] == (4, 6)
        x = torch.randn(2, 3, 64, 96)
        c3, c4, c5 = s8.backbone(x)
        assert c3.shape[-2:] == (8, 12) and c4.shape[-2:] == (4, 6) and c5.shape[-2:] == (2, 3)
        n = s8.neck
        up = lambda t, ref: F.interpolate(t, size=ref.shape[-2:], mode="bilinear", align_corners=False)
        ref = n.out(n.lat3(c3) + up(n.lat4(c4) + up(n.lat5(c5), c4), c3))
        assert torch.allclose(n(c3, c4, c5), ref, atol=1e-6)
    with pytest.raises(ValueError, match="neck_stride must be 8 or 16"):
        CameraStudent(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, neck_stride=12)))


def test_depth_branch_starts_as_the_plain_lift_and_learns():
    """``depth_blocks`` adds a 3x3 conv branch to the lift's depth logits: no keys without it, the same
    outputs as the plain lift at initialisation (its last layer is zero), gradients into every layer."""
    cfg = _small("tiny")
    plain = CameraStudent(cfg).eval()
    deep = CameraStudent(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, depth_blocks=2))).eval()
    assert not any("depth_branch" in k for k in plain.state_dict())  # earlier checkpoints keep their keys
    extra = set(deep.state_dict()) - set(plain.state_dict())
    assert extra and all(k.startswith("view.depth_branch.") for k in extra)
    deep.load_state_dict(plain.state_dict(), strict=False)
    args = _inputs()
    with torch.no_grad():
        a, b = plain(**args), deep(**args)
    assert torch.equal(a["depth"], b["depth"]) and torch.equal(a["logits"], b["logits"])
    deep.train()
    deep(**_inputs(b=2))["depth"][:, :, 3].square().mean().backward()
    branch = deep.view.depth_branch
    assert branch[-1].weight.grad.abs().sum() > 0  # the zero layer moves first; the rest follow once it has
    with pytest.raises(ValueError, match="depth_blocks must be >= 0"):
        CameraStudent(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, depth_blocks=-1)))


def test_depth_evidence_is_where_the_ray_ends_passes_and_is_hidden():
    from radocc.models.student import depth_evidence

    onehot = torch.zeros(1, 5)
    onehot[0, 2] = 1.0
    ev = depth_evidence(onehot)[0]  # (3, D)
    assert torch.equal(ev, torch.tensor([[0, 0, 1, 0, 0], [1, 1, 0, 0, 0], [0, 0, 0, 1, 1]], dtype=torch.float32))
    p = torch.rand(4, 7, 2, 3, dtype=torch.float64).softmax(1)
    ev = depth_evidence(p)
    for d in range(7):  # against the sums written out
        assert torch.allclose(ev[:, 1, d], p[:, d + 1 :].sum(1)) and torch.allclose(ev[:, 2, d], p[:, :d].sum(1))
    assert torch.allclose(ev.sum(1), torch.ones_like(p))
    assert torch.autograd.gradcheck(depth_evidence, (p.clone().requires_grad_(),))


def test_lift_evidence_pools_ends_passes_and_hidden_points_per_voxel():
    """A lift whose every ray ends in depth bin k: the evidence channels are log1p of, per voxel, the
    count of bin-k points (ends), of points in front of them (passes) and behind (hidden); the features
    are the plain lift's, the encoder takes 3 more channels, the depth logits get the evidence's gradient."""
    from radocc.ops.voxel_pool import voxel_pool_index

    cfg = _small("tiny")
    plain = CameraStudent(cfg).eval()
    ev_cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, lift_evidence=True))
    st = CameraStudent(ev_cfg).eval()
    assert set(st.state_dict()) == set(plain.state_dict())
    assert st.encoder[0].weight.shape[1] == plain.encoder[0].weight.shape[1] + 3
    view, k = st.view, 30
    with torch.no_grad():
        view.net.weight.zero_()
        view.net.bias.zero_()
        view.net.bias[k] = 50.0  # every pixel's depth: bin k
        view.net.bias[len(view.depths):] = 1.0  # context features 1
    args = _inputs()
    f = torch.randn(1, 6, cfg.student.neck_channels, 4, 6)
    with torch.no_grad():
        vol, _ = view(f, args["K"], args["cam2ego"], args["img_aug"], args["bda"], (64, 96))
        pts = frustum_points(args["K"], args["cam2ego"], args["img_aug"], args["bda"], (4, 6), (64, 96), view.depths)
        index, inside = voxel_pool_index(pts, view.grid)  # (1, 6, D, 4, 6)
    bins = torch.arange(len(view.depths)).view(1, 1, -1, 1, 1).expand_as(index)
    c = view.c
    for ch, sel in enumerate([bins == k, bins < k, bins > k]):
        counts = torch.bincount(index[inside & sel], minlength=view.grid.num_voxels).float()
        assert torch.allclose(vol[0, c + ch].reshape(-1), torch.log1p(counts), atol=1e-4)
    ends = torch.bincount(index[inside & (bins == k)], minlength=view.grid.num_voxels).float()
    assert torch.allclose(vol[0, :c].reshape(c, -1), ends.expand(c, -1), atol=1e-3)  # the features: p = 1 at bin k
    view.net.bias.data[k] = 0.0
    vol, _ = view(f, args["K"], args["cam2ego"], args["img_aug"], args["bda"], (64, 96))
    vol[:, c:].sum().backward()  # the evidence alone reaches the depth logits (the features were cut out)
    assert view.net.bias.grad[: len(view.depths)].abs().sum() > 0


def test_depth_oracle_lifts_with_the_given_bin_and_the_predicted_depth_elsewhere():
    """Where ``depth_bins`` gives a bin the frustum points carry the context features at that bin alone;
    at -1 pixels they are the plain lift's; the returned depth is the predicted one either way."""
    cfg = _small("tiny", depth_blocks=1)
    view = CameraStudent(cfg).eval().view
    f = torch.randn(2, cfg.student.neck_channels, 4, 6)
    bins = torch.full((2, 4, 6), -1, dtype=torch.int64)
    bins[0, 1, 2], bins[1, 3, 5] = 7, 40
    with torch.no_grad():
        depth, plain = view.lift(f)
        depth_o, lifted = view.lift(f, bins)
        ctx = view.net(f)[:, len(view.depths):]  # (M, C, h, w)
    assert torch.equal(depth_o, depth)
    given = bins >= 0
    assert torch.equal(lifted[~given.unsqueeze(1).expand(-1, len(view.depths), -1, -1)],
                       plain[~given.unsqueeze(1).expand(-1, len(view.depths), -1, -1)])
    for m, y, x, k in ((0, 1, 2, 7), (1, 3, 5, 40)):
        want = torch.zeros(len(view.depths), ctx.shape[1])
        want[k] = ctx[m, :, y, x]
        assert torch.allclose(lifted[m, :, y, x], want)


def test_depth_oracle_student_requires_bins_and_others_refuse_them(tmp_path):
    from radocc.models import build_student
    from radocc.models.export import export_student

    cfg = _small("tiny")
    ocfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, depth_oracle=True))
    st, plain = CameraStudent(ocfg).eval(), CameraStudent(cfg).eval()
    args = _inputs()
    h, w = st.lift_shape((64, 96))
    bins = torch.full((1, 6, h, w), -1, dtype=torch.int64)
    with pytest.raises(ValueError, match="depth_oracle"):
        st(**args)
    with pytest.raises(ValueError, match="depth_oracle"):
        plain(**args, depth_bins=bins)
    with pytest.raises(ValueError, match="shape"):
        st(**args, depth_bins=bins[..., :-1])
    plain.load_state_dict(st.state_dict())
    with torch.no_grad():  # no bin given: the oracle student is the plain one
        assert torch.allclose(st(**args, depth_bins=bins)["logits"], plain(**args)["logits"])
        FusionTeacher(ocfg).eval()([_points()], **args)  # the teacher's camera branch is not an oracle
    with pytest.raises(ValueError, match="not exported"):
        K, T = nuscenes_rig(64, 96)
        export_student(st, K, T, tmp_path / "sub" / "x.onnx")
    tcfg = dataclasses.replace(ocfg, student=dataclasses.replace(ocfg.student, kind="tpv"))
    with pytest.raises(ValueError, match="TPV"):
        build_student(tcfg)
    assert not (tmp_path / "sub").exists()  # nothing written on refusal


def test_depth_aspp_ends_the_depth_branch_starts_as_without_it_and_trains():
    """``depth_aspp``: torchvision's ASPP (dilations 1 / 3 / 6 and image pooling) before the branch's last layer,
    which starts at zero, so the student starts as the one without it; its parameters get gradients once
    the last layer is trained; refused without depth blocks."""
    from torchvision.models.segmentation.deeplabv3 import ASPP

    cfg = _small("tiny", depth_blocks=1, neck_stride=8)
    acfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, depth_aspp=True))
    torch.manual_seed(0)
    plain = CameraStudent(cfg).eval()
    st = CameraStudent(acfg).eval()
    assert isinstance(st.view.depth_branch[-2], ASPP)
    assert [m.dilation for m in st.view.depth_branch[-2].modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3)] == [(1, 1), (3, 3), (6, 6)]
    st.load_state_dict(plain.state_dict(), strict=False)
    args = _inputs()
    with torch.no_grad():
        assert torch.allclose(st(**args)["logits"], plain(**args)["logits"], atol=1e-6)
    st.train()
    torch.nn.init.normal_(st.view.depth_branch[-1].weight, std=0.1)
    st(**_inputs(b=2))["depth"].square().sum().backward()
    dead = [n for n, p in st.view.depth_branch[-2].named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert dead == []
    with pytest.raises(ValueError, match="depth_blocks >= 1"):
        CameraStudent(dataclasses.replace(acfg, student=dataclasses.replace(acfg.student, depth_blocks=0)))


def test_camera_vector_holds_bevdepths_27_entries():
    from radocc.models.student import camera_aware_input

    K = torch.tensor([[10.0, 0, 3], [0, 20, 4], [0, 0, 1]])[None, None].repeat(1, 2, 1, 1)
    aug = torch.tensor([[0.9, 0.1, 5.0], [-0.1, 0.9, -6.0], [0, 0, 1]])[None, None].repeat(1, 2, 1, 1)
    bda = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))[None]
    T = torch.eye(4)[None, None].repeat(1, 2, 1, 1)
    T[0, 1, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
    v = camera_aware_input(K, T, aug, bda, (40, 50))
    assert v.shape == (1, 2, 27)
    assert v[0, 0, :15].tolist() == pytest.approx([0.2, 0.5, 0.06, 0.1, 0.9, 0.1, 0.1, -0.1, 0.9, -0.15, -1, 0, 0, 1, 1])
    assert v[0, 1, 15:].tolist() == pytest.approx([1, 0, 0, 1, 0, 1, 0, 2, 0, 0, 1, 3])


def test_camera_aware_lift_starts_as_without_it_reads_the_camera_and_exports(tmp_path):
    """``[student] camera_aware``: both gates are exactly 1 at initialisation, so the student starts as the one
    without them; once their last layers are not zero the depth depends on the image augmentation it is told
    (same pixels, another ``img_aug``) and every gate parameter gets a gradient; the deployed student (its rig's
    camera vectors baked in) equals the student; refused without depth blocks and for the TPV student; the
    teacher's camera branch has no gates."""
    from radocc.models import build_student
    from radocc.models.export import DeployedStudent

    cfg = _small("tiny", depth_blocks=1, neck_stride=8)
    ccfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, camera_aware=True))
    torch.manual_seed(0)
    plain, st = CameraStudent(cfg).eval(), CameraStudent(ccfg).eval()
    st.load_state_dict(plain.state_dict(), strict=False)
    args = _inputs()
    with torch.no_grad():
        assert torch.allclose(st(**args)["logits"], plain(**args)["logits"], atol=1e-6)
    for gate in (st.view.context_gate, st.view.depth_gate):
        torch.nn.init.normal_(gate.net[-1].weight, std=0.5)
    torch.nn.init.normal_(st.view.depth_branch[-1].weight, std=0.1)
    other = dict(args, img_aug=args["img_aug"].clone())
    other["img_aug"][..., 1, 2] = 16.0  # every view said to be moved down by 16 pixels (the pixels are the same)
    with torch.no_grad():
        assert not torch.allclose(st(**args)["depth"], st(**other)["depth"], atol=1e-4)
        K, T = nuscenes_rig(64, 96)
        deployed = DeployedStudent(st, K, T).eval()
        assert torch.allclose(deployed(args["images"]), st(**args)["logits"], atol=1e-5)
    st.train()
    st(**_inputs(b=2))["depth"].square().sum().backward()
    dead = [n for n, p in st.view.named_parameters()
            if n.split(".")[0] in ("context_gate", "depth_gate") and (p.grad is None or p.grad.abs().sum() == 0)]
    assert dead == []
    with pytest.raises(ValueError, match="depth_blocks >= 1"):
        CameraStudent(dataclasses.replace(ccfg, student=dataclasses.replace(ccfg.student, depth_blocks=0)))
    with pytest.raises(ValueError, match="TPV"):
        build_student(dataclasses.replace(ccfg, student=dataclasses.replace(ccfg.student, kind="tpv")))
    assert not FusionTeacher(ccfg).camera.view.camera_aware


@pytest.mark.parametrize("features", ["neck", "c2"])
def test_stereo_lift_starts_as_without_it_trains_and_refuses_what_it_cannot_do(tmp_path, features):
    """``[student] stereo``: the plane-sweep branch's last layer starts at zero, so the student starts as
    the one without it (given the previous keyframe); once it is not zero, the cost against the previous
    frame changes the depth and the matching convolution gets gradients (through both frames' features,
    the previous frame's backbone without them). It takes one previous keyframe and fuses no volume of it;
    with ``history`` > 0, without the frame, as a TPV student or exported, it is refused. ``stereo_features =
    "c2"`` matches the backbone's stride-4 C2 (here 16 x 24 against the lift's 8 x 12)."""
    from radocc.engine.run import data_config
    from radocc.models import build_student
    from radocc.models.export import export_student

    cfg = _small("tiny", neck_stride=8)
    scfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, stereo=True, stereo_features=features))
    assert scfg.student.history_frames == 1 and cfg.student.history_frames == 0
    assert data_config(scfg, "baseline", False).history == 1
    torch.manual_seed(0)
    plain, st = CameraStudent(cfg).eval(), CameraStudent(scfg).eval()
    st.load_state_dict(plain.state_dict(), strict=False)
    assert st.view.match.in_channels == (64 if features == "c2" else 16)  # resnet18's layer1, or the neck
    args = _inputs(history=1)
    with torch.no_grad():
        assert torch.allclose(st(**args)["logits"], plain(**args)["logits"], atol=1e-6)
    torch.nn.init.normal_(st.view.stereo_branch[-1].weight, std=0.1)
    moved = dict(args, history_poses=torch.eye(4).expand(1, 1, 4, 4).clone())
    moved["history_poses"][0, 0, 0, 3] = -2.0
    with torch.no_grad():
        assert not torch.allclose(st(**args)["depth"], st(**moved)["depth"])
    st.train()
    st(**moved)["depth"].square().sum().backward()
    dead = [n for n, p in st.view.named_parameters()
            if (n.startswith("match") or n.startswith("stereo_branch")) and (p.grad is None or p.grad.abs().sum() == 0)]
    assert dead == []
    with pytest.raises(ValueError, match="history frame"):
        st(**_inputs())
    with pytest.raises(ValueError, match="not supported"):
        CameraStudent(dataclasses.replace(scfg, student=dataclasses.replace(scfg.student, history=1)))
    with pytest.raises(ValueError, match="stereo_features must be 'neck' or 'c2'"):
        CameraStudent(dataclasses.replace(scfg, student=dataclasses.replace(scfg.student, stereo_features="c3")))
    with torch.no_grad():  # the teacher's camera branch has no stereo lift and ignores the frame
        out = FusionTeacher(scfg).eval()([_points()], **args)
    assert out["logits"].shape[1] == 18
    with pytest.raises(ValueError, match="TPV"):
        build_student(dataclasses.replace(scfg, student=dataclasses.replace(scfg.student, kind="tpv")))
    with pytest.raises(ValueError, match="stereo = false"):
        K, T = nuscenes_rig(64, 96)
        export_student(st, K, T, tmp_path / "sub" / "x.onnx")
    assert not (tmp_path / "sub").exists()
