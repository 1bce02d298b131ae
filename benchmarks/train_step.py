"""Where a training step's time goes: the real baseline step of a preset on a real world, split into
its parts, beside the same step as Lightning runs it (``radocc train``'s loop) and beside
``radocc profile``'s step (random inputs, CE only) — all in one process, same threads.

    radocc synth --out outputs/study_hr/world --preset study_hr --workers 2
    python benchmarks/train_step.py --config study_hr --index outputs/study_hr/world/index.json [--steps 12] [--json out.json]

Parts, each the median over ``--steps`` steps after two warm-up steps (then the median over ``--rounds``):
  data        one training sample (6 images decoded and augmented, LiDAR, labels) and its collate
  forward     the student's forward pass
  loss_occ / loss_lovasz / loss_depth   each loss term (depth: the LiDAR depth targets and the BCE)
  backward    the backward pass of their sum
  optimizer   gradient clipping, AdamW, zero_grad
  checkpoint  one checkpoint as ``radocc train`` writes it (weights + optimizer state, fsync), divided by
              ``[train] checkpoint_every``
The Lightning row: ``radocc train``'s own loop (``radocc.engine.run.train``) for ``--steps`` + 2 steps,
timed from the end of its second step to the end of its last, divided by the steps between; its
checkpoints included. The ratio printed is (Lightning step) / (sum of the parts), and (sum of the parts) / (profile
step): what a run spends outside the parts, and outside the model.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def _median(ts: list[float]) -> float:
    return statistics.median(ts) if ts else 0.0


def _check_same_loss(module, batch: dict, out: dict, loss: torch.Tensor) -> None:
    """Refuse a preset whose step the split above does not reproduce (class weights, the sparse track, the TPV
    student, rendering losses): its sum must equal ``OccupancyModule._training_losses`` on the same outputs."""
    import warnings

    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # self.log() outside a Trainer warns and does nothing
        ref = module._training_losses(batch, out, None)
    if not torch.allclose(loss.detach(), ref, rtol=1e-5, atol=1e-6):
        raise SystemExit(f"benchmarks/train_step.py: the timed parts sum to a loss of {float(loss):.6f}, the training "
                         f"step's is {float(ref):.6f}: this preset's step has terms the benchmark does not split")


def parts(cfg, index: str, steps: int) -> dict[str, float]:
    """Median seconds of each part of the baseline step (see the module docstring)."""
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import (OccupancyModule, depth_loss, depth_targets, occupancy_loss, select_mask,
                                      voxel_lovasz)
    from radocc.engine.run import data_config, load_pretrained_parts

    t = cfg.train
    ds = OccDataset(index, "train", data_config(cfg, "baseline", segments=False), train=True, seed=t.seed)
    module = OccupancyModule(cfg, "baseline")
    load_pretrained_parts(module.model, cfg, "baseline")
    module.train()
    opt = module.configure_optimizers()["optimizer"]
    times: dict[str, list[float]] = {k: [] for k in ("data", "forward", "loss_occ", "loss_lovasz", "loss_depth",
                                                     "backward", "optimizer")}
    for step in range(steps + 2):
        tick = {}
        t0 = time.perf_counter()
        batch = collate([ds[(0, step % len(ds))]])
        tick["data"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = module(batch)
        tick["forward"] = time.perf_counter() - t0
        target, mask = batch["semantics"], select_mask(batch, t.loss_mask)
        t0 = time.perf_counter()
        loss = occupancy_loss(out["logits"], target, mask)
        tick["loss_occ"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if t.lambda_lovasz > 0:
            loss = loss + t.lambda_lovasz * voxel_lovasz(out["logits"], target, mask)
        tick["loss_lovasz"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        if t.lambda_depth > 0:
            bins = depth_targets(batch, cfg.student, tuple(out["depth"].shape[-2:]))
            loss = loss + t.lambda_depth * depth_loss(out["depth"], bins)
        tick["loss_depth"] = time.perf_counter() - t0
        if step == 0:  # a warm-up step: the loss split by hand above must be the training step's own
            _check_same_loss(module, batch, out, loss)
        t0 = time.perf_counter()
        loss.backward()
        tick["backward"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(module.parameters(), t.grad_clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        tick["optimizer"] = time.perf_counter() - t0
        if step >= 2:
            for k, v in tick.items():
                times[k].append(v)
    res = {k: _median(v) for k, v in times.items()}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "last.ckpt"
        t0 = time.perf_counter()
        with open(path, "wb") as f:
            torch.save({"state_dict": module.state_dict(), "optimizer_states": [opt.state_dict()]}, f)
            f.flush()
            os.fsync(f.fileno())
        secs = time.perf_counter() - t0
        res["checkpoint_mb"] = path.stat().st_size / 2**20
    res["checkpoint"] = secs / max(1, t.checkpoint_every)
    return res


def lightning_step(cfg, index: str, steps: int) -> float:
    """Seconds a step in ``radocc train``'s loop over steps 3.. (the first two are start-up): from the end of
    step 2 to the end of the last."""
    import lightning as L

    from radocc.engine.run import train

    class Clock(L.Callback):
        def __init__(self):
            self.ends = []

        def on_train_batch_end(self, *a):
            self.ends.append(time.perf_counter())

    clock = Clock()
    with tempfile.TemporaryDirectory() as tmp:
        train(cfg, index, "baseline", tmp, max_steps=steps + 2, progress=False, callbacks=[clock])
    return (clock.ends[-1] - clock.ends[1]) / (len(clock.ends) - 2)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="study_hr")
    ap.add_argument("--index", default="outputs/study_hr/world/index.json")
    ap.add_argument("--pretrained", default=None, help="a `radocc pretrain` checkpoint for the student (default: none; "
                                                       "the step's time does not depend on the weights)")
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--rounds", type=int, default=2, help="alternations of the three measurements (medians reported)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from radocc._runtime import keep_freed_memory

    keep_freed_memory()  # as radocc train does: without it every step faults in its large buffers afresh
    from radocc.commands.profile import profile
    from radocc.models import load_config

    cfg = load_config(args.config)
    cfg = dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, pretrained=args.pretrained))
    keys = ("data", "forward", "loss_occ", "loss_lovasz", "loss_depth", "backward", "optimizer", "checkpoint")
    rounds = []
    for r in range(args.rounds):  # the three measurements alternate, so a slow spell of the machine hits each
        res = parts(cfg, args.index, args.steps)
        res["sum"] = sum(res[k] for k in keys)
        res["lightning"] = lightning_step(cfg, args.index, args.steps)
        res["profile"] = profile(args.config, repeats=3, threads=args.threads, models=("student",))[0]["train_s"]
        rounds.append(res)
        print(f"round {r + 1}: parts {res['sum']:.3f} s, Lightning {res['lightning']:.3f} s, profile {res['profile']:.3f} s",
              flush=True)
    med = {k: statistics.median(x[k] for x in rounds) for k in rounds[0]}
    total, lit, prof = med["sum"], med["lightning"], med["profile"]
    print(f"{args.config} baseline step on {args.index}, {args.threads} threads, median of {args.steps} steps, "
          f"median of {args.rounds} round(s):")
    print("| part | seconds | share |")
    print("| --- | ---: | ---: |")
    for k in keys:
        print(f"| {k} | {med[k]:.3f} | {100 * med[k] / total:.0f}% |")
    print(f"| sum of the parts | {total:.3f} | 100% |")
    print(f"| Lightning's loop (radocc train) | {lit:.3f} | {100 * lit / total:.0f}% |")
    print(f"| radocc profile's step (random inputs, CE only) | {prof:.3f} | {100 * prof / total:.0f}% |")
    print(f"checkpoint: {med['checkpoint_mb']:.0f} MB every {cfg.train.checkpoint_every} steps")
    outside = total - med["forward"] - med["backward"]
    print(f"outside the forward and backward passes: {outside:.3f} s ({100 * outside / total:.0f}% of the parts)")
    print(f"ratio Lightning / parts: {lit / total:.2f}; parts / profile step: {total / prof:.2f}")
    doc = {"benchmark": "train_step", "config": args.config, "index": args.index, "threads": args.threads,
           "steps": args.steps, "rounds": rounds, "median": med, "outside_forward_backward_s": outside,
           "ratio_lightning_over_parts": lit / total, "ratio_parts_over_profile": total / prof}
    report(doc, args.json)


if __name__ == "__main__":
    main()
