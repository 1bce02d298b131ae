"""``radocc demo``: the paper's experiment on the embedded synthetic world, end to end.

Generates the ``mini`` world if absent, indexes it, trains the teacher, the baseline student and the
RadOcc student (RDC + RSC, paper weights), evaluates all three on the held-out scenes and prints the
paper-style table. Finished stages are reused on a rerun.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path


def _done(ckpt: Path, steps: int) -> bool:
    if not ckpt.exists():
        return False
    import torch

    try:
        return int(torch.load(ckpt, map_location="cpu", weights_only=True).get("global_step", -1)) >= steps
    except Exception:
        return False


def run(args: argparse.Namespace) -> int:
    import torch

    from radocc.data.index import build_index
    from radocc.data.synth import VERSION, synthesize
    from radocc.engine.run import evaluate, results_table, train
    from radocc.models import load_config

    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    world = Path(args.world) if args.world else out / ("world-quick" if args.quick else "world")
    scenes, frames = (2, 3) if args.quick else (8, 8)
    stages = []
    if not (world / VERSION / "scene.json").exists():
        t0 = time.perf_counter()
        print(f"[1/5] generating the synthetic world ({scenes} scenes x {frames} frames) in {world}")
        synthesize(world, scenes=scenes, frames=frames, seed=args.seed)
        stages.append(("synthetic world", time.perf_counter() - t0))
    index = world / "index.json"
    if not index.exists():
        build_index(world, VERSION, out=index, progress=False)
    cfg = load_config(args.config)
    steps = args.steps or (20 if args.quick else cfg.train.max_steps)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=steps, seed=args.seed))
    ckpts = {}
    plan = [("teacher", "teacher", None), ("baseline", "baseline", None), ("radocc", "distill", "teacher")]
    for i, (name, stage, teacher) in enumerate(plan):
        ckpt = out / name / "last.ckpt"
        if _done(ckpt, steps):
            print(f"[{i + 2}/5] {name}: reusing {ckpt}")
        else:
            t0 = time.perf_counter()
            print(f"[{i + 2}/5] training {name} ({stage}, {steps} steps)")
            ckpt = train(cfg, str(index), stage, out / name, teacher_ckpt=str(ckpts[teacher]) if teacher else None)
            stages.append((f"train {name}", time.perf_counter() - t0))
        ckpts[name] = ckpt
    t0 = time.perf_counter()
    print("[5/5] evaluating on the held-out scenes")
    torch.set_num_threads(2)
    rows = {"Baseline": evaluate(ckpts["baseline"], str(index), "val"), "RadOcc": evaluate(ckpts["radocc"], str(index), "val"),
            "Teacher (LiDAR+camera)": evaluate(ckpts["teacher"], str(index), "val")}
    stages.append(("evaluate", time.perf_counter() - t0))
    table = results_table(rows)
    (out / "results.md").write_text(table)
    (out / "results.json").write_text(json.dumps({"rows": rows, "stages_seconds": dict(stages), "steps": steps,
                                                  "seed": args.seed}, indent=1))
    figures = []
    try:
        from radocc.vis.demo_figures import demo_figures

        figures = demo_figures(out, ckpts, str(index))
    except Exception as err:  # figures never lose the results
        print(f"figures failed: {type(err).__name__}: {err}")
    print()
    print(table)
    for name, secs in stages:
        print(f"  {name}: {secs / 60:.1f} min")
    print(f"total {(time.perf_counter() - t_start) / 60:.1f} min. Results: {out / 'results.md'}, {out / 'results.json'}"
          + (f"; figures: {', '.join(str(f) for f in figures)}" if figures else ""))
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the paper's experiment on the embedded synthetic world")
    p.add_argument("--out", default="outputs/demo")
    p.add_argument("--quick", action="store_true", help="a smoke run: tiny world, 20 steps per model")
    p.add_argument("--config", default="tiny")
    p.add_argument("--world", default=None, help="use this synthetic world folder (generated if absent)")
    p.add_argument("--steps", type=int, default=None, help="training steps per model")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)
