"""[train] precision = "bf16-mixed": forward passes (the student's and the frozen teacher's) in bfloat16,
every loss and the rendering in float32, close to the float32 step."""
import dataclasses

import pytest
import torch

from radocc.engine.module import OccupancyModule
from radocc.engine.run import load_checkpoint, train
from radocc.models.config import apply_recipe

from test_engine import _cfg  # noqa: E402 (tests/engine is on sys.path: pytest's prepend import mode)


def _swinb(precision="32"):
    cfg = apply_recipe(_cfg(), "authors_swinb")  # every term of the recipe: RDC, semantic KL, logit KD
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, precision=precision, ema_decay=0.0))


def _batch(world, cfg):
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.run import data_config

    return collate([OccDataset(str(world / "index.json"), "train", data_config(cfg, "distill", segments=False), train=False)[0]])


def test_bf16_mixed_distillation_step_is_float32_losses_near_the_float32_step(tiny_world):
    cfg32, cfg16 = _swinb(), _swinb("bf16-mixed")
    batch = _batch(tiny_world, cfg32)
    torch.manual_seed(0)
    teacher = OccupancyModule(cfg32, "teacher").model
    m32 = OccupancyModule(cfg32, "distill", teacher=teacher)
    m16 = OccupancyModule(cfg16, "distill", teacher=teacher)
    m16.model.load_state_dict(m32.model.state_dict())
    seen = []
    hook = teacher.lidar.register_forward_hook(lambda mod, i, o: seen.append(torch.is_autocast_enabled("cpu")))
    conv = next(m for m in teacher.modules() if isinstance(m, torch.nn.Conv2d))
    hook2 = conv.register_forward_hook(lambda mod, i, o: seen.append(o.dtype))
    loss32 = m32.training_step(batch, 0)
    with torch.autocast("cpu", torch.bfloat16):  # what Lightning's "bf16-mixed" wraps the step in
        loss16 = m16.training_step(batch, 0)
    hook.remove(), hook2.remove()
    assert seen == [False, torch.float32, True, torch.bfloat16]  # the frozen teacher ran under autocast too
    assert loss16.dtype == torch.float32 and torch.isfinite(loss16)
    assert abs(loss16.item() - loss32.item()) < 0.01 * loss32.item()  # measured: 0.08%
    loss32.backward(), loss16.backward()
    g32 = torch.cat([p.grad.flatten() for p in m32.model.parameters() if p.grad is not None])
    g16 = torch.cat([p.grad.flatten() for p in m16.model.parameters() if p.grad is not None])
    assert g16.dtype == torch.float32 and torch.isfinite(g16).all()
    assert torch.nn.functional.cosine_similarity(g32, g16, dim=0) > 0.9  # measured: 0.946


@pytest.mark.slow
def test_bf16_mixed_training_keeps_float32_weights(tiny_world, tmp_path):
    cfg = _cfg()
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=2, precision="bf16-mixed"))
    ckpt = train(cfg, str(tiny_world / "index.json"), "baseline", tmp_path / "b", progress=False)
    got_cfg, _, state = load_checkpoint(ckpt)
    assert got_cfg.train.precision == "bf16-mixed"
    assert all(v.dtype == torch.float32 for v in state.values() if v.is_floating_point())
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())


def test_unknown_precision_is_refused():
    cfg = _cfg()
    with pytest.raises(ValueError, match=r"precision must be one of \('32', 'bf16-mixed'\), got '16-mixed'"):
        OccupancyModule(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, precision="16-mixed")), "baseline")
