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


# The paper's weights under the normalisation of the authors' code (docs/DESIGN.md, "kl_reduction").
DEFAULT_VARIANT = "rdc_rsc_bin"


def run(args: argparse.Namespace) -> int:
    import torch

    from radocc.commands.ablate import _done, ensure_eval, ensure_run, load_variants, teacher_eval
    from radocc.data.index import build_index
    from radocc.data.synth import VERSION, synthesize
    from radocc.engine.run import results_table, train
    from radocc.models import load_config

    t_start = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    world = Path(args.world) if args.world else out / ("world-quick" if args.quick else "world")
    scenes, frames = (2, 3) if args.quick else (8, 8)
    stages = []
    if not (world / VERSION / "scene.json").exists():
        t0 = time.perf_counter()
        print(f"[1/5] generating the synthetic world ({scenes} scenes x {frames} frames) in {world}", flush=True)
        summary = synthesize(world, scenes=scenes, frames=frames, seed=args.seed)
        stages.append(("synthetic world", time.perf_counter() - t0))
        from radocc.data.synth.generate import reference_line

        if line := reference_line(summary):  # the mini preset's own world at seed 0 (not --quick's)
            print(f"  {line}", flush=True)
    index = world / "index.json"
    if not index.exists():
        build_index(world, VERSION, out=index, progress=False)
    cfg = load_config(args.config)
    steps = args.steps or (20 if args.quick else cfg.train.max_steps)
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_steps=steps, seed=args.seed))
    variants, _ = load_variants(args.variants_file)
    if args.radocc_variant not in variants or variants[args.radocc_variant]["stage"] != "distill":
        raise ValueError(f"--radocc-variant {args.radocc_variant!r} is not a distill variant of {args.variants_file}")
    # relative cost per step (teacher, baseline, distill) measured on this machine; the first stage calibrates
    weight = {"teacher": 1.0, "baseline": 0.65, "distill": 1.15}
    per_unit = None

    def eta(remaining: list[str]) -> str:
        if per_unit is None:
            return ""
        secs = per_unit * steps * sum(weight[r] for r in remaining) + 30
        return f" (about {secs / 60:.0f} min left)"

    teacher = out / "teacher" / "last.ckpt"
    if _done(teacher, steps):
        print(f"[2/5] teacher: reusing {teacher}", flush=True)
    else:
        t0 = time.perf_counter()
        print(f"[2/5] training the teacher (LiDAR + camera, {steps} steps)", flush=True)
        teacher = train(cfg, str(index), "teacher", out / "teacher")
        stages.append(("train teacher", time.perf_counter() - t0))
        per_unit = stages[-1][1] / steps / weight["teacher"]
        print(f"  done in {stages[-1][1] / 60:.1f} min" + eta(["baseline", "distill"]), flush=True)
    runs = {}
    for k, (name, variant) in enumerate((("baseline", "baseline"), ("radocc", args.radocc_variant))):
        t0 = time.perf_counter()
        left = ["baseline", "distill"][k:]
        meta = ensure_run(cfg, variant, variants[variant], args.seed, steps, world, out, teacher,
                          f"[{k + 3}/5] {name}: ", variants=variants)
        if time.perf_counter() - t0 > 60:
            stages.append((f"train {name} ({variant})", time.perf_counter() - t0))
            per_unit = stages[-1][1] / steps / weight[left[0]]
            print(f"  done in {stages[-1][1] / 60:.1f} min" + eta(left[1:]), flush=True)
        runs[name] = (variant, meta)
    t0 = time.perf_counter()
    print("[5/5] evaluating on the held-out scenes (Occ3D mIoU, lidarseg mIoU, RayIoU)", flush=True)
    torch.set_num_threads(2)
    rows = {}
    for name, label in (("baseline", "Baseline"), ("radocc", "RadOcc")):
        variant, meta = runs[name]
        rows[label if variant == DEFAULT_VARIANT or name == "baseline" else f"RadOcc ({variant})"] = ensure_eval(
            meta, out / "runs" / f"{variant}-s{args.seed}", index, "val", rayiou=True)
    rows["Teacher (LiDAR+camera)"] = teacher_eval(teacher, index, "val", rayiou=True)
    stages.append(("evaluate", time.perf_counter() - t0))
    table = results_table(rows)
    (out / "results.md").write_text(table)
    (out / "results.json").write_text(json.dumps({"rows": rows, "stages_seconds": dict(stages), "steps": steps,
                                                  "seed": args.seed, "radocc_variant": args.radocc_variant}, indent=1))
    figures = []
    ckpts = {"teacher": teacher, "baseline": out / "runs" / f"baseline-s{args.seed}" / "last.ckpt",
             "radocc": out / "runs" / f"{args.radocc_variant}-s{args.seed}" / "last.ckpt"}
    try:
        from radocc.vis.demo_figures import demo_figures

        runs_root = out / "figure-runs"
        runs_root.mkdir(exist_ok=True)
        for name, ck in ckpts.items():  # training curves: each run's own logs
            link = runs_root / name
            if not link.exists():
                link.symlink_to(ck.parent.resolve(), target_is_directory=True)
        figures = demo_figures(out, ckpts, str(index), runs_root=runs_root)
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
    p.add_argument("--radocc-variant", default=DEFAULT_VARIANT,
                   help="the distill variant shown as RadOcc (configs/ablations.toml; default: the paper's weights "
                        "100 / 10 / 10 with the KL averaged over bins as in the authors' code; rdc_rsc = per-ray KL)")
    p.add_argument("--variants-file", default=str(Path(__file__).resolve().parents[3] / "configs" / "ablations.toml"))
    p.set_defaults(func=run)
