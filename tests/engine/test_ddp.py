"""Lightning DDP training on two CPU processes (gloo)."""
import json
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


@pytest.mark.slow
def test_two_process_ddp_training_shards_data_and_keeps_replicas_equal(tmp_path):
    world = tmp_path / "world"
    synthesize(world, scenes=3, frames=2, seed=5, progress=False)
    build_index(world, VERSION, out=world / "index.json", progress=False)
    out = tmp_path / "run"
    out.mkdir()
    script = tmp_path / "ddp_train.py"
    script.write_text(SCRIPT.format(tests=os.path.dirname(__file__), index=str(world / "index.json"), out=str(out)))
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0, r1 = (json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0["world"] == r1["world"] == 2 and r0["backend"] == "gloo"
    assert len(r0["seen"]) == len(r1["seen"]) == 6
    # step s: rank 0 takes stream item 2s, rank 1 item 2s + 1; with 4 training samples each pass of
    # two steps covers all four, so within a pass the ranks never share a sample
    for s in range(0, 6, 2):
        assert len(set(r0["seen"][s : s + 2] + r1["seen"][s : s + 2])) == 4
    assert r0["params"] == r1["params"]  # DDP all-reduced the gradients: the replicas stayed identical
    ckpt = torch.load(out / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 6
