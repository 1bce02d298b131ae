"""The TPV student (sparse track): reference-point projection, point decoder = dense volume at voxel
centres, gradients, and the engine's sparse-track training for two steps."""
import dataclasses
import math

import pytest
import torch

from radocc.data.cameras import nuscenes_rig
from radocc.models import TPVStudent, build_student, load_config
from radocc.models.config import GridConfig, TPVConfig
from radocc.ops.rays import pixel_to_ray

GRID = GridConfig(lower=(-8.0, -8.0, -1.0), upper=(8.0, 8.0, 2.2), voxel_size=(0.8, 0.8, 0.8))


def _cfg(**tpv):
    cfg = load_config("tiny")
    s = dataclasses.replace(cfg.student, kind="tpv", image_size=(64, 96), neck_channels=16)
    t = TPVConfig(**{**dict(channels=16, heads=2, layers=1, downsample=2, pillar_points=2, points=4, hybrid_points=2,
                            ffn_channels=16, hidden_channels=16), **tpv})
    return dataclasses.replace(cfg, grid=GRID, student=s, tpv=t)


def _inputs(b=1, h=64, w=96, aug=False):
    K, T = nuscenes_rig(h, w)
    img_aug = torch.eye(3).expand(b, 6, 3, 3).clone()
    bda = torch.eye(4).expand(b, 4, 4).clone()
    if aug:  # a scale + rotation + shift of the image, a BEV rotation and flip
        a = math.radians(4.0)
        img_aug[:] = torch.tensor([[1.05 * math.cos(a), -1.05 * math.sin(a), 3.0], [1.05 * math.sin(a), 1.05 * math.cos(a), -2.0],
                                   [0.0, 0.0, 1.0]])
        r = math.radians(20.0)
        bda[:, :3, :3] = torch.tensor([[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]]) \
            @ torch.diag(torch.tensor([-1.0, 1.0, 1.0]))
    return dict(images=torch.randn(b, 6, 3, h, w), K=K[None].repeat(b, 1, 1, 1), cam2ego=T[None].repeat(b, 1, 1, 1),
                img_aug=img_aug, bda=bda)


def test_reference_points_land_on_the_pixel_the_camera_model_predicts():
    """Each visible reference point's pixel, cast back as a ray (radocc.ops.rays, an independent
    path: solve instead of project), passes through the 3D point; the points behind a camera are -2."""
    torch.manual_seed(0)
    m = TPVStudent(_cfg())
    inp = _inputs(aug=True)
    ref, hit = m.reference_pixels(inp["K"], inp["cam2ego"], inp["img_aug"], inp["bda"])
    pts = torch.cat([m._to_metres(p) for p in m.plane_points().values()])  # (Q, R, 3), grid frame
    h, w = m.image_size
    assert hit.any() and not hit.all()
    for n in range(6):
        ok = (ref[0, n] >= 0).all(-1)  # (Q, R)
        uv = ref[0, n][ok] * torch.tensor([w, h])
        o, d = pixel_to_ray(uv, inp["K"][0, n], inp["cam2ego"][0, n], inp["img_aug"][0, n], inp["bda"][0])
        p = pts[ok]
        along = ((p - o) * d).sum(-1, keepdim=True)
        assert (along > 0).all()
        assert (p - o - along * d).norm(dim=-1).max() < 1e-3  # metres off the ray
        assert ((ref[0, n][~ok]) == -2).all()
        assert torch.equal(hit[0, n], ok.any(-1))


def test_point_decoder_equals_the_dense_volume_at_voxel_centres():
    torch.manual_seed(0)
    m = TPVStudent(_cfg()).eval()
    grid = GRID.build()
    X, Y, Z = grid.shape
    idx = torch.stack(torch.meshgrid(torch.arange(X), torch.arange(Y), torch.arange(Z), indexing="ij"), -1).view(-1, 3)
    centres = torch.tensor(grid.lower) + (idx + 0.5) * torch.tensor(grid.voxel_size)
    outside = torch.tensor([[100.0, 0.0, 0.0], [0.0, 0.0, -5.0]])
    with torch.no_grad():
        out = m(**_inputs(), points=[torch.cat([centres, outside])])
    dense = out["logits"][0].permute(1, 2, 3, 0).reshape(-1, 18)
    assert torch.allclose(out["point_logits"][0][:-2], dense, atol=1e-5)
    assert out["point_inside"][0][:-2].all() and not out["point_inside"][0][-2:].any()
    assert out["logits"].shape == (1, 18, X, Y, Z) and out["depth"] is None


def test_untrained_tpv_student_starts_at_the_free_prior_and_every_parameter_learns():
    torch.manual_seed(0)
    m = build_student(_cfg())
    assert isinstance(m, TPVStudent)
    out = m(**_inputs(b=2), points=[torch.randn(30, 3) * 4, torch.randn(20, 3) * 4])
    p_free = out["logits"].detach().softmax(1)[:, -1]
    assert 0.5 < float(p_free.mean()) < 0.99
    (out["logits"].square().mean() + sum(p.square().mean() for p in out["point_logits"])).backward()
    dead = [n for n, p in m.named_parameters() if p.requires_grad and (p.grad is None or p.grad.abs().sum() == 0)]
    assert dead == []


def test_rebatched_cross_attention_equals_the_masked_reference():
    """Each camera attending from its visible queries only (the fast path) gives the planes that
    attending from every query with a mask gives, forward and backward."""
    torch.manual_seed(0)
    m = TPVStudent(_cfg(layers=2)).double()
    inp = {k: v.double() for k, v in _inputs(b=2, aug=True).items()}
    outs = []
    for rebatch in (True, False):
        m.rebatch = rebatch
        m.zero_grad()
        planes = m.planes(**inp)
        sum((v * torch.linspace(-1, 1, v.numel(), dtype=v.dtype).view_as(v)).sum() for v in planes.values()).backward()
        outs.append(([planes[k] for k in planes], [p.grad.clone() for p in m.parameters() if p.grad is not None]))
    for a, b in zip(outs[0][0] + outs[0][1], outs[1][0] + outs[1][1]):
        assert torch.allclose(a, b, atol=1e-10)


def test_bad_tpv_configs_are_refused():
    with pytest.raises(ValueError, match="downsample"):
        TPVStudent(_cfg(downsample=3))
    with pytest.raises(ValueError, match="multiple of pillar_points"):
        TPVStudent(_cfg(points=3))
    cfg = _cfg()
    with pytest.raises(ValueError, match="kind must be one of"):
        build_student(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, kind="bevformer")))
    with pytest.raises(ValueError, match="history"):
        TPVStudent(cfg)(**_inputs(), history_images=torch.zeros(1, 1, 6, 3, 64, 96))


def test_onnx_export_of_the_tpv_student_equals_pytorch(tmp_path):
    import numpy as np
    import onnxruntime as ort

    from radocc.models.export import export_student

    torch.manual_seed(0)
    m = TPVStudent(_cfg()).eval()
    K, T = nuscenes_rig(64, 96)
    path = export_student(m, K, T, tmp_path / "tpv.onnx")
    x = torch.randn(1, 6, 3, 64, 96)
    with torch.no_grad():
        ref = m(x, K[None], T[None], torch.eye(3).expand(1, 6, 3, 3), torch.eye(4)[None])["logits"].numpy()
    out = ort.InferenceSession(str(path)).run(None, {"images": x.numpy()})[0]
    assert out.shape == ref.shape and np.abs(out - ref).max() < 1e-4


def test_a_tpv_checkpoint_where_a_dense_student_is_expected_gets_one_clear_message():
    from radocc.engine.run import load_state
    from radocc.models import CameraStudent

    cfg = _cfg()
    tpv, dense = TPVStudent(cfg), CameraStudent(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, kind="lss")))
    with pytest.raises(ValueError, match=r'x.ckpt holds a TPV \(sparse-track\) student.s weights; this baseline model is a dense'):
        load_state(dense, tpv.state_dict(), cfg, "baseline", "x.ckpt")
    with pytest.raises(ValueError, match=r'holds a dense \(LSS\) student.s weights; this distill model is a TPV'):
        load_state(tpv, dense.state_dict(), cfg, "distill", "y.ckpt")


def test_tpv_student_runs_under_bf16_autocast_close_to_float32():
    # [train] precision = "bf16-mixed": the cross-attention scatter sums bfloat16 rows into a float32 accumulator
    torch.manual_seed(0)
    st = TPVStudent(_cfg()).eval()
    inp = _inputs(aug=True)
    with torch.no_grad():
        ref = st(**inp)["logits"]
        with torch.autocast("cpu", torch.bfloat16):
            got = st(**inp)["logits"]
    assert got.dtype == torch.bfloat16
    assert ((got.float() - ref).norm() / ref.norm()) < 2e-2  # measured on the tpv_tiny preset: 2.2e-3
