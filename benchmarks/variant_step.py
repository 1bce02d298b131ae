"""Seconds a training step of ``configs/ablations.toml`` variants takes in ``radocc train``'s own Lightning loop, on a
world's real samples, side by side in one process: every variant in turn for ``--steps`` steps, round after round
(``--rounds``), so that a machine whose speed drifts moves every row alike; the median over the rounds.

    python benchmarks/variant_step.py --variants baseline_bf16_nhwc,baseline_fast [--config study_hr]
        [--index outputs/study_hr/world/index.json] [--steps 30] [--rounds 3] [--json out.json]

A variant's step here is the one ``radocc study`` trains it with (its resolved config, the preset's pretrained
backbone when ``--pretrained`` is given, checkpoints off), timed as benchmarks/train_step.py's Lightning row (from
the end of its second step to the end of its last): its data loading, forward, losses, backward, clipping and
optimizer step, no start-up. Baseline-stage variants only (a distiller needs a teacher). The ratio printed is each row's median over the first variant's
(below 1: faster); the last column is what ``--steps 2200`` would take at that pace.
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402
from train_step import lightning_step  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--variants", default="baseline_bf16_nhwc,baseline_fast")
    ap.add_argument("--config", default="study_hr")
    ap.add_argument("--index", default="outputs/study_hr/world/index.json")
    ap.add_argument("--pretrained", default=None, help="a `radocc pretrain` checkpoint for the students (the step's "
                                                       "time does not depend on the weights)")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from radocc.commands.ablate import load_variants, variant_config
    from radocc.models import load_config

    variants, _ = load_variants(Path(__file__).resolve().parents[1] / "configs" / "ablations.toml")
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in variants]
    if unknown:
        raise SystemExit(f"benchmarks/variant_step.py: unknown variant(s) {unknown} (configs/ablations.toml)")
    distill = [n for n in names if variants[n].get("stage", "distill") != "baseline"]
    if distill:
        raise SystemExit(f"benchmarks/variant_step.py: {distill} are not baseline-stage variants")
    base = load_config(args.config)
    cfgs = {}
    for n in names:
        cfg = variant_config(base, variants[n], 0, args.steps + 2, Path(args.index).parent)
        cfgs[n] = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, checkpoint_every=10**9),
                                      student=dataclasses.replace(cfg.student, pretrained=args.pretrained))
    times: dict[str, list[float]] = {n: [] for n in names}
    for r in range(args.rounds):
        for n in names:
            times[n].append(lightning_step(cfgs[n], args.index, args.steps))
            print(f"round {r + 1} {n}: {times[n][-1]:.3f} s a step", flush=True)
    med = {n: statistics.median(v) for n, v in times.items()}
    print(f"{args.config} on {args.index}, {args.threads} threads, {args.steps} steps a row, median of {args.rounds} rounds:")
    print(f"| variant | s a step | ratio to {names[0]} | 2200 steps |")
    print("| --- | ---: | ---: | ---: |")
    for n in names:
        print(f"| {n} | {med[n]:.3f} | {med[n] / med[names[0]]:.2f} | {2200 * med[n] / 60:.1f} min |")
    report({"benchmark": "variant_step", "config": args.config, "index": args.index, "threads": args.threads,
            "steps": args.steps, "rounds": args.rounds, "seconds": times, "median": med,
            "ratio": {n: med[n] / med[names[0]] for n in names}}, args.json)


if __name__ == "__main__":
    main()
