"""Lightning DDP training on two CPU processes (gloo)."""
import csv
import json
import math
import os
import subprocess
import sys
import textwrap

import pytest
import torch

from radocc.data.index import build_index
from radocc.data.synth import VERSION, synthesize

SCRIPT = textwrap.dedent("""
    import json, os, sys
    import torch
    import lightning as L
    torch.set_num_threads(1)
    sys.path.insert(0, {tests!r})
    from test_faults import _cfg
    from radocc.engine.run import train
    {patch}
    class Record(L.Callback):
        seen = []
        def on_train_batch_start(self, trainer, module, batch, batch_idx):
            self.seen.append(batch["token"][0])
        def on_train_end(self, trainer, module):
            flat = torch.cat([p.detach().reshape(-1) for p in module.model.parameters()])
            with open(os.path.join({out!r}, f"rank{{trainer.global_rank}}.json"), "w") as f:
                json.dump({{"world": trainer.world_size, "seen": self.seen, "params": flat[:2000].tolist(),
                           "backend": torch.distributed.get_backend()}}, f)

    train(_cfg(), {index!r}, "baseline", {out!r}, devices=2, progress=False, callbacks=[Record()])
""")

# Rank 1 alone gets a NaN occupancy loss at its third step (global step 2).
NAN_ON_RANK1 = textwrap.dedent("""
    import radocc.engine.module as module
    _real, _calls = module.occupancy_loss, []
    def _nan_on_rank1(*a, **k):
        _calls.append(1)
        loss = _real(*a, **k)
        return loss * float("nan") if torch.distributed.get_rank() == 1 and len(_calls) == 3 else loss
    module.occupancy_loss = _nan_on_rank1
""")


def _run_ddp(tmp_path, patch: str = ""):
    """Trains the fault tests' 6-step baseline on 2 gloo processes; returns (out, rank records, stdout)."""
    world = tmp_path / "world"
    synthesize(world, scenes=3, frames=2, seed=5, progress=False)
    build_index(world, VERSION, out=world / "index.json", progress=False)
    out = tmp_path / "run"
    out.mkdir()
    script = tmp_path / "ddp_train.py"
    script.write_text(SCRIPT.format(tests=os.path.dirname(__file__), index=str(world / "index.json"), out=str(out),
                                    patch=patch))
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    return out, ranks, proc.stdout


@pytest.mark.slow
def test_two_process_ddp_shards_data_keeps_replicas_equal_and_skips_a_nan_on_every_rank(tmp_path):
    # one 6-step run on 2 gloo processes (each run costs 30-50 s on 2 cores, so sharding, replica equality and the
    # NaN skip are checked on the same one): rank 1 alone gets a NaN occupancy loss at global step 2
    out, (r0, r1), stdout = _run_ddp(tmp_path, NAN_ON_RANK1)
    assert r0["world"] == r1["world"] == 2 and r0["backend"] == "gloo"
    assert len(r0["seen"]) == len(r1["seen"]) == 6
    # step s: rank 0 takes stream item 2s, rank 1 item 2s + 1; with 4 training samples each pass of
    # two steps covers all four, so within a pass the ranks never share a sample
    for s in range(0, 6, 2):
        assert len(set(r0["seen"][s : s + 2] + r1["seen"][s : s + 2])) == 4
    # the run finished (a rank-local skip would have left rank 0 waiting in the all-reduce)
    assert torch.load(out / "last.ckpt", weights_only=True)["global_step"] == 6
    # DDP all-reduced the gradients and both replicas skipped the same step: they stayed identical
    assert r0["params"] == r1["params"]
    assert all(math.isfinite(p) for p in r0["params"])
    assert stdout.count("non-finite loss") == 1  # rank 1 names the term once
    assert "rank 1, step 2: non-finite loss {'loss_occ': nan}, step skipped on every rank (1 of at most" in stdout
    rows = list(csv.DictReader(open(next(out.rglob("metrics.csv")))))
    skipped = [r for r in rows if r.get("train/non_finite_steps")]
    assert len(skipped) == 1 and float(skipped[0]["train/non_finite_steps"]) == 1.0 and skipped[0]["step"] == "2"
