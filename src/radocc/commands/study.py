"""``radocc study``: the [regime] experiment. The ``study`` world (4x the demo's training frames),
``radocc pretrain`` of the ``study`` preset's backbone + neck on its training images, a teacher whose
camera branch starts from it (when a variant distils), then students (each from the pretrained backbone) of a variant group,
evaluated on the held-out scenes and tabulated with mean ± std over seeds. Every stage is cached
(the world is resumable per scene, pretraining and runs like ``radocc ablate``'s)."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

# Minutes each stage takes on the 2-core development machine (Xeon 2.0 GHz; docs/results.md, "The study
# regime" and "The dense-track rows in the study regime"): the world 13.2, pretraining 3.9, the teacher
# 800 steps at 1.33 s, a baseline 12-14.5, a distilled student 25.6 (the paper's recipe) to 32 (Hinton KD),
# one of the authors' recipes 42.4 (every LiDAR-return pixel rendered, 3.2 s a step).
STAGE_MINUTES = {"world": 13.0, "pretrain": 4.0, "teacher": 27.0, "baseline": 15.0, "distill": 29.0,
                 "distill_authors": 43.0}


def run(args: argparse.Namespace) -> int:
    from radocc.commands import ablate
    from radocc.data.index import build_index
    from radocc.data.synth import PRESETS, VERSION, synthesize
    from radocc.models import load_config

    out = Path(args.out)
    if args.teacher and not Path(args.teacher).is_file():  # ablate would train a new teacher at that path
        raise SystemExit(f"radocc study: --teacher {args.teacher}: no such checkpoint (nothing written)")
    world = Path(args.world) if args.world else out / "world"
    variants, groups = ablate.load_variants(args.variants_file)
    names = ablate.variant_names(args.variants, variants, groups)
    seeds = args.seeds.split(",")
    base = load_config(args.config)
    if args.cached_only:  # tabulate what is cached: nothing generated or trained
        if not (world / "index.json").exists():
            raise SystemExit(f"radocc study --cached-only: {world / 'index.json'}: no world to tabulate (nothing written)")
        print(f"radocc study: the cached runs of {len(names)} variant(s) x {len(seeds)} seed(s) in {out}, "
              "nothing trained", flush=True)
        return ablate.run(_ablate_args(args, world, cached_only=True))
    todo = stages_to_run(base, names, variants, seeds, out, world, args.steps, args.teacher)
    est = sum(STAGE_MINUTES[k] * n for k, n in todo)
    speed = measured_speed(out, variants, base.train.max_steps)
    here = ""
    if speed and todo:
        kinds = ", ".join(f"{k} {r:.2f}x ({n})" for k, (r, n) in speed.items() if k != "all")
        here = (f"; the {speed['all'][1]} run(s) cached in {out} took {kinds} that, so about "
                f"{local_minutes(todo, speed):.0f} min here")
    print(f"radocc study: {len(names)} variant(s) x {len(seeds)} seed(s) in {out}; about {est:.0f} min on the reference "
          f"2-core CPU for what is not cached ({', '.join(k for k, _ in todo) or 'nothing'}){here}", flush=True)
    t0 = time.perf_counter()
    if not (world / VERSION / "scene.json").exists():
        preset = args.world_preset or (args.config if args.config in PRESETS else "study")
        p = PRESETS[preset]
        print(f"generating the {preset} world ({p.scenes} scenes x {p.frames} frames, {p.val_scenes} held out, "
              f"{p.image[0]} x {p.image[1]} cameras) in {world}", flush=True)
        summary = synthesize(world, preset=preset, seed=args.seed, progress=not args.quiet, workers=args.workers)
        print(f"  world in {(time.perf_counter() - t0) / 60:.1f} min", flush=True)
        from radocc.data.synth.generate import reference_line

        if line := reference_line(summary):
            print(f"  {line}", flush=True)
    if not (world / "index.json").exists():
        build_index(world, VERSION, out=world / "index.json", progress=False)
    rc = ablate.run(_ablate_args(args, world, cached_only=False))
    print(f"radocc study: {(time.perf_counter() - t0) / 60:.1f} min in all this sitting")
    return rc


def _ablate_args(args: argparse.Namespace, world: Path, cached_only: bool) -> argparse.Namespace:
    """`radocc ablate`'s arguments for a study sitting: the held-out val split of the world, every
    student pretrained."""
    return argparse.Namespace(variants=args.variants, seeds=args.seeds, world=str(world), eval_index=None, split="val",
                              teacher=args.teacher, out=args.out, config=args.config, steps=args.steps,
                              threads=args.threads, table=args.table, variants_file=args.variants_file,
                              quiet=args.quiet, cached_only=cached_only, pretrain=True, baseline=args.baseline)


def stages_to_run(base, names: list[str], variants: dict, seeds: list[str], out: Path, world: Path,
                  steps: int | None = None, teacher: str | None = None) -> list[tuple[str, float]]:
    """The stages a sitting will run that are not cached, each as (STAGE_MINUTES key, multiple): the
    world; each distinct pretraining the sitting's students (every one pretrained, a variant's own
    ``pretrain`` table giving its own) and the teacher (the preset's) use; the teacher when a variant
    distils, no ``teacher`` checkpoint is given and OUT/teacher holds none trained for this preset at
    ``steps`` (default the preset's); each
    run not cached with its resolved config, in proportion to the preset's steps: ``steps`` for a run, or
    the variant's own ``max_steps`` where it sets them."""
    from radocc.commands import ablate
    from radocc.data.synth import VERSION

    todo: list[tuple[str, float]] = []
    if not (world / VERSION / "scene.json").exists():
        todo.append(("world", 1))
    t_steps = steps or base.train.max_steps
    pre = ablate.pretrained_variants(variants)
    runs = [(n, s) for n in names for s in seeds if not ablate.is_cached_run(base, n, pre[n], int(s), t_steps, world, out)]
    shared = out / "teacher" / "last.ckpt"
    needs_teacher = teacher is None and any(ablate.distils(n, variants) for n in names) and ablate.teacher_status(
        shared, ablate.shared_teacher_config(base, t_steps, True, out), t_steps) != "done"
    users = [pre[n] for n, _ in runs]
    pretrainings = {ablate.pretrain_ckpt(base, v, out)[1] for v in users + ([{"pretrain": True}] if needs_teacher else [])}
    todo += [("pretrain", 1) for ckpt in sorted(pretrainings) if not ckpt.exists()]
    if needs_teacher:
        todo.append(("teacher", 1))
    per = base.train.max_steps
    todo += [(_stage_kind(variants[n]), ablate.variant_steps(variants[n], t_steps) / per) for n, _ in runs]
    return todo


def measured_speed(out: Path, variants: dict, per: int) -> dict[str, tuple[float, int]] | None:
    """How much slower than STAGE_MINUTES this machine trains, from the runs cached in OUT/runs: for
    each STAGE_MINUTES kind that has finished runs of a known variant, the median over them of
    (train_seconds / 60) / (STAGE_MINUTES of the kind x the run's steps / ``per``, the preset's steps,
    as ``stages_to_run`` counts them), with the number of runs it rests on; under ``"all"`` the same
    over every such run. None where OUT has none. Kinds keep their own ratio because they do not
    scale alike from one preset to another (in the study_hr world a baseline took 2.8x its study-preset
    minutes, Hinton KD 1.7x). A run resumed from a checkpoint is left out (its ``train_seconds`` covers
    only the sitting that finished it)."""
    import json
    from statistics import median

    ratios: dict[str, list[float]] = {}
    for path in sorted((Path(out) / "runs").glob("*/run.json")):
        try:
            meta = json.loads(path.read_text())  # its "config" is the resolved config as JSON text
            steps = int(json.loads(meta["config"])["train"]["max_steps"])
            secs, name = float(meta["train_seconds"]), meta["variant"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if name not in variants or "resumed_at_step" in meta or steps <= 0 or secs <= 0:
            continue
        kind = _stage_kind(variants[name])
        ratios.setdefault(kind, []).append(secs / 60 / (STAGE_MINUTES[kind] * steps / per))
    if not ratios:
        return None
    speed = {k: (median(r), len(r)) for k, r in sorted(ratios.items())}
    every = [x for r in ratios.values() for x in r]
    speed["all"] = (median(every), len(every))
    return speed


def local_minutes(todo: list[tuple[str, float]], speed: dict[str, tuple[float, int]]) -> float:
    """The minutes ``todo`` (as ``stages_to_run`` gives it) should take on this machine: each stage's
    STAGE_MINUTES x its multiple x the measured ratio of its kind, or of all runs where its kind has
    none cached (the world, pretraining and the teacher never do)."""
    return sum(STAGE_MINUTES[k] * n * speed.get(k, speed["all"])[0] for k, n in todo)


def _stage_kind(variant: dict) -> str:
    """The STAGE_MINUTES entry of a variant's run."""
    if variant["stage"] != "distill":
        return "baseline"
    return "distill_authors" if str(variant.get("recipe", "")).startswith("authors") else "distill"


def add_parser(sub: argparse._SubParsersAction) -> None:
    default_file = Path(__file__).resolve().parents[3] / "configs" / "ablations.toml"
    p = sub.add_parser("study", help="the study regime: 4x world, pretrained backbones, variants x seeds (cached)")
    p.add_argument("--out", default="outputs/study")
    p.add_argument("--world", default=None, help="the study world folder (default OUT/world; generated if absent)")
    p.add_argument("--config", default="study")
    p.add_argument("--variants", default="study", help="variant or group names of configs/ablations.toml")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--steps", type=int, default=None, help="training steps per model (default: the preset's; a variant that sets max_steps keeps its own)")
    p.add_argument("--seed", type=int, default=0, help="the world's seed")
    p.add_argument("--world-preset", default=None, choices=("study", "study_wide", "study_hr"),
                   help="the `radocc synth` preset of the world generated when it is absent (default: the --config "
                        "name where it is a world preset, so study_hr for --config study_hr; else study)")
    p.add_argument("--workers", type=int, default=1, help="scenes of the world made at once, a process each")
    p.add_argument("--teacher", default=None,
                   help="a trained teacher checkpoint to distil from instead of OUT/teacher's (e.g. the study world's "
                        "for the study_hr world: it sees the students' images at its own camera size)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--table", default="study", help="table file stem in OUT")
    p.add_argument("--baseline", default=None, help="the variant the table's deltas, pairs and 2-std bar are "
                                                    "taken against (default: baseline)")
    p.add_argument("--variants-file", default=str(default_file))
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--cached-only", action="store_true",
                   help="train nothing: evaluate and tabulate the runs cached in OUT (the world must exist)")
    p.set_defaults(func=run)
