"""``radocc profile --config C[,C2...]``: parameters, training and inference seconds per sample of
the student, the teacher and the distillation step, like the paper's supplementary complexity
table; several presets side by side in one run, and (``--ops N``) torch.profiler's top operators."""
from __future__ import annotations

import argparse
import statistics
import time


def _inputs(config: str, threads: int | None):
    """The preset's config and random camera inputs of its size (batch 1, the nuScenes-like rig)."""
    import torch

    from radocc.data.cameras import nuscenes_rig
    from radocc.models import load_config

    if threads:
        torch.set_num_threads(threads)
    cfg = load_config(config)
    h, w = cfg.student.image_size
    K, T = nuscenes_rig(h, w)
    k = cfg.student.history_frames
    inp = dict(images=torch.randn(1, 6, 3, h, w), K=K[None], cam2ego=T[None], img_aug=torch.eye(3).expand(1, 6, 3, 3).clone(),
               bda=torch.eye(4)[None])
    if k:
        inp.update(history_images=torch.randn(1, k, 6, 3, h, w), history_poses=torch.eye(4).expand(1, k, 4, 4).clone())
    return cfg, inp


MODELS = ("student", "teacher", "distill")


def profile(config: str, repeats: int = 3, num_rays: int = 4096, threads: int | None = None,
            precision: str | None = None, models: tuple[str, ...] = MODELS) -> list[dict]:
    """Seconds per sample of each model's training and inference at ``precision`` (``"32"`` or
    ``"bf16-mixed"``; default: the preset's ``[train] precision``), as training runs them: forward passes
    under the precision's autocast, losses and the distillation's rendering in float32.

    ``models``: which rows to time, in this order, a subset of ``("student", "teacher", "distill")`` (the
    baseline student, the teacher, the student + distillation step); the teacher is built only for the last two."""
    unknown = [m for m in models if m not in MODELS]
    if unknown or not models:
        raise ValueError(f"models must be a non-empty subset of {MODELS}, got {tuple(models)}")
    import torch
    import torch.nn.functional as F

    from radocc.distill import RenderedDistillation
    from radocc.engine.module import check_precision
    from radocc.models import FusionTeacher, build_student

    cfg, inp = _inputs(config, threads)
    precision = precision or cfg.train.precision
    check_precision(precision)

    def ac():
        return torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16-mixed")
    grid = cfg.grid.build()
    h, w = cfg.student.image_size
    n_pts = 30000
    pts = [torch.rand(n_pts, 5) * torch.tensor([grid.upper[0] - grid.lower[0], grid.upper[1] - grid.lower[1], 4.0, 255.0, 0.0])
           + torch.tensor([grid.lower[0], grid.lower[1], -1.0, 0.0, 0.0])]
    target = torch.randint(0, 18, (1, *grid.shape))
    seg = torch.zeros(1, 6, h, w, dtype=torch.long)
    student = build_student(cfg)
    teacher = FusionTeacher(cfg) if {"teacher", "distill"} & set(models) else None
    distill = RenderedDistillation(grid, num_rays=num_rays)

    def timed(fn):
        fn()
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    def train_student():
        student.train()
        with ac():
            logits = student(**inp)["logits"]
        F.cross_entropy(logits.float(), target).backward()

    def infer_student():
        student.eval()
        with torch.no_grad(), ac():
            student(**inp)

    def train_teacher():
        teacher.train()
        with ac():
            logits = teacher(pts, **inp)["logits"]
        F.cross_entropy(logits.float(), target).backward()

    def infer_teacher():
        teacher.eval()
        with torch.no_grad(), ac():
            teacher(pts, **inp)

    def train_distill():
        student.train()
        teacher.eval()
        with torch.no_grad(), ac():
            t_logits = teacher(pts, **inp)["logits"].float()
        with ac():
            s_logits = student(**inp)["logits"].float()
        loss = F.cross_entropy(s_logits, target) + sum(distill(t_logits, s_logits, inp["K"], inp["cam2ego"], (h, w),
                                                               inp["img_aug"], inp["bda"], segments=seg).values())
        loss.backward()

    params = lambda m: sum(p.numel() for p in m.parameters()) / 1e6  # noqa: E731
    # each row: its label, its training step, its inference pass (distillation changes nothing at inference: the
    # student's, timed once where both rows are asked) and the module whose parameters it counts
    specs = {"student": ("student (baseline)", train_student, infer_student, student),
             "teacher": ("teacher", train_teacher, infer_teacher, teacher),
             "distill": ("student + distillation", train_distill, infer_student, student)}
    rows, infer_s = [], {}
    for m in models:
        label, train, infer, module = specs[m]
        train_s = timed(train)
        if infer not in infer_s:
            infer_s[infer] = timed(infer)
        rows.append({"model": label, "train_s": train_s, "infer_s": infer_s[infer], "params_m": params(module)})
    return rows


def top_ops(config: str, limit: int = 12, threads: int | None = None) -> str:
    """torch.profiler's table of the student training step's most expensive operators (self CPU
    time, grouped by input shape), three steps after two warm-up steps."""
    import torch
    import torch.nn.functional as F
    from torch.profiler import ProfilerActivity, profile as torch_profile

    from radocc.models import build_student

    cfg, inp = _inputs(config, threads)
    target = torch.randint(0, 18, (1, *cfg.grid.build().shape))
    student = build_student(cfg).train()

    def step():
        F.cross_entropy(student(**inp)["logits"], target).backward()

    step(), step()
    with torch_profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(3):
            step()
    return prof.key_averages(group_by_input_shape=True).table(sort_by="self_cpu_time_total", row_limit=limit,
                                                              max_name_column_width=32, max_shapes_column_width=60)


def run(args: argparse.Namespace) -> int:
    names = [c.strip() for c in args.config.split(",") if c.strip()]
    precisions = [p.strip() for p in args.precision.split(",") if p.strip()] if args.precision else [None]
    # each preset at each precision, side by side in this one run; a name is "preset" or "preset@precision"
    runs = [(c, p) for c in names for p in precisions]
    configs = [c if p is None else f"{c}@{p}" for c, p in runs]
    results = {}
    for config, (name, prec) in zip(configs, runs):
        try:
            rows = profile(name, args.repeats, args.rays, args.threads, prec)
        except ValueError as err:
            print(f"radocc profile: {err}")
            return 2
        results[config] = rows
        print(f"| Model ({config}) | Training (s/sample) | Inference (s/sample) | #Param |")
        print("| --- | ---: | ---: | ---: |")
        for r in rows:
            print(f"| {r['model']} | {r['train_s']:.2f} | {r['infer_s']:.2f} | {r['params_m']:.2f}M |")
        print()
    if len(configs) > 1:
        ref = results[configs[0]][0]["train_s"]
        print("student training step, measured in this run: " + "; ".join(
            f"{c} {results[c][0]['train_s']:.3f} s ({results[c][0]['train_s'] / ref:.2f}x {configs[0]})" for c in configs))
    if args.ops:
        for config in names:
            print(f"\nstudent training step of {config}, top operators (torch.profiler, 3 steps):")
            print(top_ops(config, args.ops, args.threads))
    if args.json:
        import json

        print(json.dumps(results))
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("profile", help="parameters and seconds per sample of student, teacher, distillation step")
    p.add_argument("--config", required=True, help="preset name (tiny, study, r50, swinb) or TOML path; several, "
                   "comma-separated, are measured side by side in this run (e.g. tiny,study)")
    p.add_argument("--ops", type=int, default=0, help="also print the N most expensive operators of each student step")
    p.add_argument("--json", action="store_true", help="also print the measurements as JSON")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--rays", type=int, default=4096, help="rays per distillation step")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--precision", default=None,
                   help="comma-separated: 32, bf16-mixed; each preset is timed at each (default: its [train] precision)")
    p.set_defaults(func=run)
