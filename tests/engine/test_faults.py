"""Faults: SIGKILL mid-run then --resume, a kill during a checkpoint write, non-finite losses."""
import dataclasses
import os
import signal
import subprocess
import sys
import textwrap

import pytest
import torch

from radocc.engine.run import evaluate, train
from radocc.models import load_config


def _cfg(**train):
    cfg = load_config("tiny")
    s = dataclasses.replace(cfg.student, image_size=(32, 88), neck_channels=16, context_channels=8, decoder_channels=8,
                            decoder_blocks=2)
    tr = dataclasses.replace(cfg.train, workers=0, num_rays=256, warmup_iters=2, lr=2e-3, max_steps=6, checkpoint_every=2,
                             **train)
    return dataclasses.replace(cfg, student=s, train=tr)


@pytest.fixture(scope="module")
def world(make_world):
    return make_world("fault_world", scenes=3, frames=2, seed=5)  # 4 training samples


def _weights(ckpt):
    return {k: v for k, v in torch.load(ckpt, weights_only=True)["state_dict"].items() if k.startswith("model.")}


KILL_SCRIPT = textwrap.dedent("""
    import dataclasses, os, signal, sys
    import torch
    import lightning as L
    torch.set_num_threads(1)
    sys.path.insert(0, {tests!r})
    from test_faults import _cfg
    from radocc.engine.run import train

    class Kill(L.Callback):
        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            if trainer.global_step == {kill_at}:
                os.kill(os.getpid(), signal.SIGKILL)

    train(_cfg(), {index!r}, "baseline", {out!r}, progress=False, callbacks=[Kill()])
""")


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_ends_like_an_uninterrupted_run(world, tmp_path):
    torch.set_num_threads(1)
    index = str(world / "index.json")
    full = train(_cfg(), index, "baseline", tmp_path / "full", progress=False)
    script = KILL_SCRIPT.format(tests=os.path.dirname(__file__), kill_at=5, index=index, out=str(tmp_path / "killed"))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    ckpt = tmp_path / "killed" / "last.ckpt"
    assert torch.load(ckpt, weights_only=True)["global_step"] == 4  # the step-4 checkpoint survived the kill
    resumed = train(_cfg(), index, "baseline", tmp_path / "killed", resume=True, progress=False)
    assert torch.load(resumed, weights_only=True)["global_step"] == 6
    a, b = _weights(full), _weights(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6, rtol=1e-5), k
    ra, rb = evaluate(full, index, "val", progress=False), evaluate(resumed, index, "val", progress=False)
    assert ra["miou"] == pytest.approx(rb["miou"], abs=1e-9) and ra["voxels"] == rb["voxels"]


TORN_WRITE_SCRIPT = textwrap.dedent("""
    import io, os, signal, sys
    import torch
    torch.set_num_threads(1)
    sys.path.insert(0, {tests!r})
    from test_faults import _cfg
    from radocc.engine.run import train

    real_save, calls = torch.save, []

    def torn_save(obj, f, *a, **k):
        calls.append(1)
        if len(calls) < 2 or not hasattr(f, "write"):
            return real_save(obj, f, *a, **k)
        buf = io.BytesIO()
        real_save(obj, buf)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])  # half the checkpoint is on disk ...
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)                 # ... when the process dies

    torch.save = torn_save
    train(_cfg(), {index!r}, "baseline", {out!r}, progress=False)
""")


@pytest.mark.slow
def test_a_kill_during_a_checkpoint_write_leaves_the_previous_one_intact(world, tmp_path):
    index = str(world / "index.json")
    out = tmp_path / "run"
    script = TORN_WRITE_SCRIPT.format(tests=os.path.dirname(__file__), index=index, out=str(out))
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert (out / "last.ckpt.tmp").exists()  # the torn write went to the temporary file
    assert torch.load(out / "last.ckpt", weights_only=True)["global_step"] == 2  # the step-2 checkpoint is whole
    last = train(_cfg(), index, "baseline", out, resume=True, progress=False)
    assert torch.load(last, weights_only=True)["global_step"] == 6


def test_non_finite_losses_are_skipped_logged_and_stop_the_run(world, tmp_path, monkeypatch, capsys):
    import radocc.engine.module as module

    real = module.occupancy_loss
    calls = []

    def sometimes_nan(*a, **k):
        calls.append(1)
        loss = real(*a, **k)
        return loss * float("nan") if len(calls) in (2, 3) else loss

    monkeypatch.setattr(module, "occupancy_loss", sometimes_nan)
    index = str(world / "index.json")
    last = train(_cfg(max_bad_steps=3), index, "baseline", tmp_path / "skip", progress=False)
    ckpt = torch.load(last, weights_only=True)
    # Lightning counts a skipped batch as a step (its optimizer step sees no gradient and changes nothing)
    assert ckpt["global_step"] == 6 and len(calls) == 6
    assert all(torch.isfinite(v).all() for k, v in ckpt["state_dict"].items() if v.is_floating_point())
    assert "non-finite loss {'loss_occ': nan}, step skipped (1 of at most 3)" in capsys.readouterr().out
    import csv

    rows = list(csv.DictReader(open(next((tmp_path / "skip").rglob("metrics.csv")))))
    assert any(r.get("train/non_finite_steps") for r in rows)

    calls.clear()
    monkeypatch.setattr(module, "occupancy_loss", lambda *a, **k: real(*a, **k) * float("inf"))
    with pytest.raises(RuntimeError, match="stopping: 3 steps had a non-finite loss"):
        train(_cfg(max_bad_steps=3), index, "baseline", tmp_path / "stop", progress=False)
    # the run stopped at its third batch: the last checkpoint is the one of step 2, not a finished run
    assert torch.load(tmp_path / "stop" / "last.ckpt", weights_only=True)["global_step"] == 2
