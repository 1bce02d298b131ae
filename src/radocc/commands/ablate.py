"""``radocc ablate``: distillation variants x seeds on the embedded world, each run cached.

Variants come from ``configs/ablations.toml`` (a stage plus [train] and [student] overrides). Every (variant, seed)
run lives in ``OUT/runs/<variant>-s<seed>/`` with its resolved config (``config.json``), its
checkpoint and its evaluations (``eval-<split>.json``); a finished run or evaluation is never redone,
so the table can be filled over several sittings. All students share one frozen teacher, trained only
when a variant of the sitting distils from it. The table
(``OUT/ablation.md`` / ``.json``, a dot plot in ``.png``) gives mean and sample standard deviation over the seeds that are done.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
import tomllib
from pathlib import Path


def load_variants(path: str | Path) -> tuple[dict, dict]:
    """``(variants, groups)`` from an ablation TOML; unknown [train] / [student] fields are refused here."""
    from radocc.models.config import StudentConfig, TrainConfig, _build

    path = Path(path)
    data = tomllib.loads(path.read_text())
    variants = data.get("variants", {})
    for name, v in variants.items():
        if v.get("stage") not in ("baseline", "distill"):
            raise ValueError(f"{path}: variant {name!r}: stage must be 'baseline' or 'distill', got {v.get('stage')!r}")
        if "recipe" in v:
            from radocc.models.config import load_recipe

            try:
                load_recipe(v["recipe"])
            except ValueError as err:
                raise ValueError(f"{path}: variant {name!r}: {err}") from err
        _build(TrainConfig, dict(v.get("train", {})), f"{path}:variants.{name}.train")
        _build(StudentConfig, dict(v.get("student", {})), f"{path}:variants.{name}.student")
        if "pretrain" in v:
            from radocc.models.config import PretrainConfig

            if not isinstance(v["pretrain"], (bool, dict)):
                raise ValueError(f"{path}: variant {name!r}: pretrain must be true or a table of [pretrain] fields, "
                                 f"got {v['pretrain']!r}")
            _build(PretrainConfig, dict(v["pretrain"]) if isinstance(v["pretrain"], dict) else {},
                   f"{path}:variants.{name}.pretrain")
        if "init" in v:
            if v["init"] not in variants or "init" in variants[v["init"]]:
                raise ValueError(f"{path}: variant {name!r}: init must name a variant without an init of its own, "
                                 f"got {v['init']!r}")
    groups = data.get("groups", {})
    for g, names in groups.items():
        bad = [n for n in names if n not in variants]
        if bad:
            raise ValueError(f"{path}: group {g!r} names unknown variants {bad}")
    return variants, groups


def _ckpt_state(ckpt: Path) -> dict | None:
    """The checkpoint's contents, or None when it is missing or unreadable."""
    import torch

    if not ckpt.exists():
        return None
    try:
        return torch.load(ckpt, map_location="cpu", weights_only=True)
    except Exception:
        return None


def _done(ckpt: Path, steps: int | None) -> bool:
    """Whether ``ckpt`` finished a run of ``steps`` steps; ``None``: of the length the run itself resolved
    and recorded in the checkpoint's config (an epoch-based run)."""
    state = _ckpt_state(ckpt)
    if state is None:
        return False
    try:
        if steps is None:
            steps = int(state["hyper_parameters"]["config"]["train"]["max_steps"])
        return int(state.get("global_step", -1)) >= steps
    except Exception:
        return False


def variant_student(base, variant: dict) -> dict:
    """The preset's [student] table with the variant's overrides, as plain TOML-like values."""
    from radocc.engine.run import _tuples_to_lists

    return {**_tuples_to_lists(dataclasses.asdict(base.student)), **variant.get("student", {})}


def variant_steps(variant: dict, steps: int) -> int:
    """A run's length: the sitting's ``steps``, unless the variant sets its own ``max_steps``."""
    return variant.get("train", {}).get("max_steps", steps)


def pretrained_variants(variants: dict) -> dict:
    """Every variant with ``pretrain`` on (``radocc ablate --pretrain`` / ``radocc study``), a variant's own
    ``pretrain`` table kept."""
    return {n: dict(v, pretrain=v.get("pretrain", True)) for n, v in variants.items()}


def variant_config(base, variant: dict, seed: int, steps: int, world: Path):
    """The variant's resolved config: the preset, then its recipe, then its own [train] and [student]
    fields, with ``seed`` and ``steps`` (the sitting's length, unless the variant sets ``max_steps``
    itself: a variant about training length keeps it)."""
    from radocc.models.config import StudentConfig, TrainConfig, _build

    student = variant_student(base, variant)
    train = dict(dataclasses.asdict(base.train))
    if variant.get("recipe"):  # the recipe first, then the variant's own [train] fields
        from radocc.models.config import load_recipe

        train.update(load_recipe(variant["recipe"]))
    train.update(variant.get("train", {}))
    train.update(seed=seed, max_steps=variant_steps(variant, steps))
    if train.get("segments") == "slic":
        train["segments"] = str(world / "segments-slic")
    return dataclasses.replace(base, recipe=variant.get("recipe", base.recipe), train=_build(TrainConfig, train, "variant"),
                               student=_build(StudentConfig, student, "variant"))


def with_init(variant: dict, seed: int, out: Path) -> dict:
    """The variant with ``init = "<other>"`` resolved to [train] init_from = OUT/runs/<other>-s<seed>/last.ckpt."""
    if "init" not in variant:
        return variant
    init_ckpt = out / "runs" / f"{variant['init']}-s{seed}" / "last.ckpt"
    return dict(variant, train=dict(variant.get("train", {}), init_from=str(init_ckpt)))


PRETRAIN_FIELDS = ("backbone", "backbone_weights", "image_size", "neck_channels", "neck_stride", "num_classes", "depth_min",
                   "depth_max")
"""The [student] fields a pretraining depends on (the rest of the student does not change it)."""
_ADDED_LATER = {"neck_stride": 16}
"""Fields added to PRETRAIN_FIELDS after pretrainings were cached: at these values they stay out of
the hash, so those pretrainings (and the runs that use them) stay cached."""
LIFT_PRETRAIN_FIELDS = ("depth_step", "depth_blocks", "depth_aspp", "context_channels", "lift_upsample")
"""The [student] fields a pretraining with a lift depth head ([pretrain] lift_depth_weight > 0) also depends on."""
_PRETRAIN_ADDED_LATER = {"lift_depth_weight": 0.0}
"""[pretrain] fields added after pretrainings were cached: at these values they stay out of the hash."""


def pretrain_config(base, variant: dict):
    """The config ``radocc pretrain`` runs for a variant with ``pretrain = true`` (the preset's
    [pretrain] table) or ``pretrain = { ... }`` (overrides of it), and its run folder's name: a hash of
    the student fields it depends on and the [pretrain] table, so a change pretrains anew."""
    import hashlib

    from radocc.models.config import PretrainConfig, StudentConfig, _build

    student = variant_student(base, variant)
    student.pop("pretrained", None)
    over = variant["pretrain"] if isinstance(variant["pretrain"], dict) else {}
    pre = _build(PretrainConfig, {**dataclasses.asdict(base.pretrain), **over}, "variant pretrain")
    cfg = dataclasses.replace(base, student=_build(StudentConfig, student, "variant"), pretrain=pre)
    fields = {f: student[f] for f in PRETRAIN_FIELDS if _ADDED_LATER.get(f, object()) != student[f]}
    if pre.lift_depth_weight > 0:
        fields.update({f: student[f] for f in LIFT_PRETRAIN_FIELDS})
    table = {k: v for k, v in dataclasses.asdict(pre).items() if _PRETRAIN_ADDED_LATER.get(k, object()) != v}
    key = json.dumps({"student": fields, "pretrain": table}, sort_keys=True)
    return cfg, hashlib.sha1(key.encode()).hexdigest()[:10]


def pretrain_ckpt(base, variant: dict, out: Path):
    """The variant's pretraining config and its checkpoint path, OUT/pretrain/<hash>/last.ckpt."""
    cfg, key = pretrain_config(base, variant)
    return cfg, out / "pretrain" / key / "last.ckpt"


def with_pretrain(variant: dict, base, out: Path) -> dict:
    """The variant with ``pretrain`` resolved to [student] pretrained = OUT/pretrain/<hash>/last.ckpt."""
    if not variant.get("pretrain"):
        return variant
    _, ckpt = pretrain_ckpt(base, variant, out)
    return dict(variant, student=dict(variant.get("student", {}), pretrained=str(ckpt)))


def distils(name: str, variants: dict) -> bool:
    """Whether training variant ``name`` needs the teacher: it distils, or the run it starts from does."""
    v = variants[name]
    return v["stage"] == "distill" or ("init" in v and distils(v["init"], variants))


def ensure_pretrain(base, variant: dict, world: Path, out: Path, prefix: str = "", progress: bool = True) -> Path:
    """``radocc pretrain`` for the variant's backbone on the world's training images, unless cached."""
    from radocc.engine.pretrain import pretrain

    cfg, ckpt = pretrain_ckpt(base, variant, out)
    check_pretrain_world(ckpt.parent, world)
    if _done(ckpt, cfg.pretrain.steps):
        return ckpt
    print(f"{prefix}pretraining the {cfg.student.backbone} backbone ({cfg.pretrain.steps} steps) in {ckpt.parent}", flush=True)
    t0 = time.perf_counter()
    pretrain(cfg, str(world / "index.json"), ckpt.parent, resume=ckpt.exists(), progress=progress)
    print(f"  pretrained in {(time.perf_counter() - t0) / 60:.1f} min", flush=True)
    return ckpt


def check_pretrain_world(folder: Path, world: Path) -> None:
    """A pretraining folder records the world it trains on (``world.txt``, written on first use; a
    folder cached before has none and is taken as this world's). The folder's name hashes the config,
    not the world, so a cached pretraining of another world under the same OUT is refused, not reused."""
    record = Path(folder) / "world.txt"
    here = str(Path(world).resolve())
    if record.exists():
        there = record.read_text().strip()
        if there != here:
            raise ValueError(f"{folder} holds a pretraining on the world {there}, not on {here}: "
                             f"use another --out for this world (nothing was changed)")
        return
    record.parent.mkdir(parents=True, exist_ok=True)
    record.write_text(here + "\n")


def resolve(variant: dict, seed: int, out: Path, base) -> dict:
    """``init`` and ``pretrain`` of a variant resolved to checkpoint paths (nothing is trained)."""
    return with_pretrain(with_init(variant, seed, out), base, out)


def ensure_slic(world: Path) -> Path:
    """SLIC maps of every camera image of the world (``radocc segments``; resumable)."""
    from radocc.commands.segments import precompute
    from radocc.segments.slic import slic_segments

    out = world / "segments-slic"
    stats = precompute(world / "samples", out, slic_segments, progress=False)
    if stats["failed"]:
        raise RuntimeError(f"SLIC failed on {len(stats['failed'])} images, e.g. {stats['failed'][0]}")
    return out


def same_config(cached_json: str | None, cfg) -> bool:
    """Whether a cached run's config equals ``cfg``; fields added to the config since the run was
    cached count as their defaults, and ``train.workers`` is not compared: every sample's
    augmentation is seeded by its place in the stream, so the number of loader processes changes
    the speed of a run, not its weights (tests/engine/test_engine.py checks this)."""
    from radocc.engine.run import _tuples_to_lists
    from radocc.models import ModelConfig
    from radocc.models.config import _build

    if not cached_json:
        return False
    try:
        cached = _build(ModelConfig, _tuples_to_lists(json.loads(cached_json)), "cached run")
    except ValueError:  # a field that no longer exists
        return False
    return dataclasses.replace(cached, train=dataclasses.replace(cached.train, workers=cfg.train.workers)) == cfg


def is_cached_run(base, name: str, variant: dict, seed: int, steps: int, world: Path, out: Path) -> bool:
    """Whether OUT/runs/<name>-s<seed> holds a run of the variant's resolved config (:func:`same_config`;
    a run of another preset or length is not)."""
    mp = out / "runs" / f"{name}-s{seed}" / "run.json"
    if not mp.exists():
        return False
    return same_config(json.loads(mp.read_text()).get("config"),
                       variant_config(base, resolve(variant, seed, out, base), seed, steps, world))


def shared_teacher_config(base, steps: int, pretrained: bool, out: Path):
    """The config a sitting trains the shared teacher with: the preset at ``steps`` steps and seed 0, its
    camera branch from the preset's pretraining (OUT/pretrain/<hash>) when ``pretrained``."""
    tcfg = dataclasses.replace(base, train=dataclasses.replace(base.train, max_steps=steps, seed=0))
    if pretrained:
        _, pre = pretrain_ckpt(base, {"pretrain": True}, out)
        tcfg = dataclasses.replace(tcfg, teacher=dataclasses.replace(tcfg.teacher, pretrained=str(pre)))
    return tcfg


def teacher_status(teacher: Path, tcfg, steps: int) -> str:
    """The shared teacher checkpoint against ``tcfg``, read once: "missing" (absent or unreadable),
    "stale" (trained with another config, :func:`same_config`: another preset must not teach this
    sitting's students), "partial" (this config, fewer than ``steps`` steps: resume it) or "done"."""
    state = _ckpt_state(Path(teacher))
    if state is None:
        return "missing"
    try:
        current = same_config(json.dumps(state["hyper_parameters"]["config"]), tcfg)
    except (TypeError, KeyError):
        current = False
    if not current:
        return "stale"
    return "done" if int(state.get("global_step", -1)) >= steps else "partial"


def set_teacher_aside(teacher: Path) -> Path:
    """Move a stale shared teacher's folder to ``<folder>-<its stamp>`` (nothing is deleted); its path."""
    folder = Path(teacher).parent
    aside = folder.with_name(f"{folder.name}-{teacher_stamp(teacher).replace(':', '-')}")
    folder.rename(aside)
    return aside


def teacher_stamp(teacher: Path) -> str:
    """Identity of a teacher checkpoint for the cache: size and modification time."""
    st = Path(teacher).stat()
    return f"{st.st_size}:{st.st_mtime_ns}"


def ensure_run(base, name: str, variant: dict, seed: int, steps: int, world: Path, out: Path, teacher: Path,
               prefix: str = "", progress: bool = True, variants: dict | None = None,
               cached_only: bool = False) -> dict | None:
    """Train ``OUT/runs/<name>-s<seed>`` unless a finished run with the same resolved config is
    cached; returns its ``run.json`` (config, seed, training seconds, evaluations). A variant with
    ``init = "<other>"`` starts from the other variant's run of the same seed (trained first if absent).
    ``cached_only``: train nothing (no run, no pretraining); None where the run would have to be."""
    from radocc.engine.run import train

    run_dir = out / "runs" / f"{name}-s{seed}"
    init_stamp = ""
    if "init" in variant:
        if variants is None or variant["init"] not in variants:
            raise ValueError(f"variant {name!r}: init {variant.get('init')!r} is not a known variant")
        if ensure_run(base, variant["init"], variants[variant["init"]], seed, steps, world, out, teacher, prefix,
                      progress, cached_only=cached_only) is None:
            return None
        variant = with_init(variant, seed, out)
        init_stamp = "|init " + teacher_stamp(Path(variant["train"]["init_from"]))
    if variant.get("pretrain"):
        pcfg, pre = pretrain_ckpt(base, variant, out)
        if cached_only and not _done(pre, pcfg.pretrain.steps):
            print(f"{prefix}{name} seed {seed}: its pretraining is not cached; left out (--cached-only)", flush=True)
            return None
        pre = ensure_pretrain(base, variant, world, out, prefix, progress)
        variant = with_pretrain(variant, base, out)
        init_stamp += "|pretrain " + teacher_stamp(pre)
    cfg = variant_config(base, variant, seed, steps, world)
    steps = cfg.train.max_steps  # a variant's own max_steps wins over the sitting's
    if cfg.train.segments.endswith("segments-slic") and variant["stage"] == "distill":
        ensure_slic(world)
    cfg_json = json.dumps(dataclasses.asdict(cfg), sort_keys=True)
    meta_path = run_dir / "run.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    ckpt = run_dir / "last.ckpt"
    stamp = teacher_stamp(teacher) if variant["stage"] == "distill" else None
    if init_stamp:
        stamp = (stamp or "") + init_stamp
    if cfg.train.epochs > 0:  # the length to announce: train() resolves the same from the split
        from radocc.engine.run import steps_for_epochs

        n_train = len(json.loads((world / "index.json").read_text())["splits"]["train"])
        steps = steps_for_epochs(n_train, cfg.train.epochs, cfg.train.batch_size, 1)
    # train() resolves an epoch-based run's length (less any bad samples it skips) and records it in the checkpoint
    done_at = None if cfg.train.epochs > 0 else steps
    if same_config(meta.get("config"), cfg) and _done(ckpt, done_at):
        legacy = "teacher_stamp" not in meta and meta.get("teacher", str(teacher)) == str(teacher)  # cached before stamps
        if meta.get("teacher_stamp") == stamp or legacy:
            if "teacher_stamp" not in meta:
                meta["teacher_stamp"] = stamp
                meta_path.write_text(json.dumps(meta, indent=1))
            print(f"{prefix}{name} seed {seed}: cached", flush=True)
            return meta
        if not cached_only:
            print(f"  {name} seed {seed}: the teacher changed since the cached run; retraining")
    if cached_only:
        print(f"{prefix}{name} seed {seed}: no cached run of this sitting's config and teacher; left out (--cached-only)",
              flush=True)
        return None
    if meta.get("config") is not None and not same_config(meta.get("config"), cfg):
        print(f"  {name} seed {seed}: config changed since the cached run; retraining")
    skips = cfg.train.epochs > 0 and cfg.train.skip_bad_samples
    length = f"up to {steps} steps, less the bad samples skipped" if skips else f"{steps} steps"
    # a run of this config that was interrupted (partial.json beside its last checkpoint) continues
    # where its checkpoint stopped: train(resume=True) gives the uninterrupted run's weights; "this config"
    # as for a finished run (same_config: a field added since counts as its default)
    partial_path = run_dir / "partial.json"
    partial = json.loads(partial_path.read_text()) if partial_path.exists() else {}
    start = 0
    if same_config(partial.get("config"), cfg) and partial.get("teacher_stamp") == stamp:
        state = _ckpt_state(ckpt)  # None (missing or unreadable): train anew
        start = int(state.get("global_step", 0)) if state is not None else 0
    again = f", resuming at step {start}" if start else ""
    print(f"{prefix}{name} seed {seed}: training ({variant['stage']}, {length}{again})", flush=True)
    run_dir.mkdir(parents=True, exist_ok=True)
    partial_path.write_text(json.dumps({"config": cfg_json, "teacher_stamp": stamp}))
    t0 = time.perf_counter()
    train(cfg, str(world / "index.json"), variant["stage"], run_dir,
          teacher_ckpt=str(teacher) if variant["stage"] == "distill" else None, progress=progress,
          resume=start > 0)
    meta = {"config": cfg_json, "variant": name, "seed": seed, "train_seconds": time.perf_counter() - t0,
            "teacher": str(teacher), "teacher_stamp": stamp, "evals": {}}
    if start:
        meta["resumed_at_step"] = start  # train_seconds: the sitting that finished it (the interrupted part unknown)
    meta_path.write_text(json.dumps(meta, indent=1))
    partial_path.unlink()
    return meta


def ensure_eval(meta: dict, run_dir: Path, eval_index: Path, split: str, **kw) -> dict:
    """The run's evaluation on ``(eval_index, split)``, computed once and cached in its run.json."""
    from radocc.engine.run import evaluate

    key = f"{Path(eval_index).resolve()}:{split}" + "".join(f":{k}={v}" for k, v in sorted(kw.items()))
    if key not in meta.get("evals", {}):
        t0 = time.perf_counter()
        res = evaluate(run_dir / "last.ckpt", str(eval_index), split, progress=False, **kw)
        res["eval_seconds"] = time.perf_counter() - t0
        meta.setdefault("evals", {})[key] = res
        (run_dir / "run.json").write_text(json.dumps(meta, indent=1))
    return meta["evals"][key]


def teacher_eval(teacher: Path, eval_index: Path, split: str, rayiou: bool = False) -> dict:
    """The frozen teacher's evaluation on ``(eval_index, split)``, cached beside its checkpoint in
    ``eval-<split>.json`` and computed again when the checkpoint (its mtime) or the index changes, or
    when RayIoU is asked for and the cached one has none."""
    from radocc.engine.run import evaluate

    teacher, index = Path(teacher), str(Path(eval_index).resolve())
    path = teacher.parent / f"eval-{split}.json"
    if path.exists():
        res = json.loads(path.read_text())
        # files written by the demo before the index was recorded were always of its own world's index
        if (res.get("ckpt_mtime") == teacher.stat().st_mtime and res.get("eval_index", index) == index
                and (not rayiou or "rayiou" in res)):
            return res
    res = dict(evaluate(teacher, index, split, rayiou=rayiou, progress=False), ckpt_mtime=teacher.stat().st_mtime,
               eval_index=index)
    path.write_text(json.dumps(res))
    return res


def summarize(rows: dict[str, list[dict]], variants: dict, split: str, teacher: dict | None = None,
              baseline: str = "baseline") -> tuple[str, dict]:
    """The mean ± std table of the runs per variant, with deltas against the mean of ``baseline`` (a
    variant name: the reference row, by default the one named so) and, given
    the ``teacher``'s evaluation, its row and the share of the baseline-to-teacher gap each variant
    closes, ``(variant - baseline) / (teacher - baseline)`` on the mean (Occ3D / lidarseg mIoU; "-"
    where the teacher is not above the baseline).

    Its last two columns answer whether a variant beats the baseline beyond seed noise: the paired
    Occ3D mIoU delta, mean ± std over the seeds both have run (``variant[s] - baseline[s]``, their count
    in brackets), and whether the variant's mean clears the baseline's mean by more than twice the
    baseline's sample std over seeds (the bar, printed under the caption; "-" with under 2 baseline
    seeds, the variant's seed count in brackets where it has fewer than the baseline)."""
    def ms(vals):
        vals = [v for v in vals if v == v]
        if not vals:
            return math.nan, math.nan
        m = sum(vals) / len(vals)
        sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else math.nan
        return m, sd

    def fmt(m, sd):
        if m != m:
            return "-"
        return f"{m:.2f} ± {sd:.2f}" if sd == sd else f"{m:.2f}"

    def diff(v, b):
        return f"{v - b:+.2f}" if v == v and b == b else "-"

    ref = rows.get(baseline, [])
    base, base_sd = ms([r["miou"] for r in ref])
    base_l = ms([r["lidarseg_miou"] for r in ref])[0]
    base_by_seed = {r["seed"]: r["miou"] for r in ref if r["miou"] == r["miou"]}
    n_base = len(base_by_seed)
    bar = base + 2 * base_sd if n_base > 1 else math.nan
    out = {}
    head = f"| Variant | What | Seeds | mIoU | Δ vs {baseline} | lidarseg mIoU |"
    if teacher is not None:
        head += " Δ lidarseg | teacher gap closed (mIoU / lidarseg) |"
    head += " paired Δ mIoU (seeds) | mean > baseline + 2 std |"
    caption = f"Occ3D mIoU (%) on {split}, mean ± sample std over seeds (mask_camera); lidarseg mIoU likewise"
    if bar == bar:
        caption += f"; {baseline} + 2 std = {bar:.2f} ({base:.2f} + 2 x {base_sd:.2f}, {n_base} seeds)"
    lines = [caption + "\n", head, "|" + " --- |" * head.count(" |")]
    if teacher is not None:
        lines.append(f"| teacher | the frozen LiDAR + camera teacher every distiller learns from | 0 | {teacher['miou']:.2f} | "
                     f"{diff(teacher['miou'], base)} | {teacher['lidarseg_miou']:.2f} | "
                     f"{diff(teacher['lidarseg_miou'], base_l)} | - | - | - |")

    def closed(v, b, t):  # no gap to close where the teacher is not a point above the baseline: a share of a smaller
        # gap is noise (the study_hr teacher's lidarseg 0.02 above the baseline printed 21726%)
        return f"{100 * (v - b) / (t - b):.0f}%" if v == v and b == b and t - b >= 1.0 else "-"

    for name, rs in rows.items():
        m, sd = ms([r["miou"] for r in rs])
        lm, lsd = ms([r["lidarseg_miou"] for r in rs])
        seeds = sorted(r["seed"] for r in rs)
        out[name] = {"seeds": seeds, "miou_mean": m, "miou_std": sd, "lidarseg_mean": lm, "lidarseg_std": lsd,
                     "miou": [r["miou"] for r in rs], "lidarseg": [r["lidarseg_miou"] for r in rs]}
        other = name != baseline
        delta = diff(m, base) if other else "-"
        line = f"| {name} | {variants[name].get('about', '')} | {','.join(map(str, seeds))} | {fmt(m, sd)} | {delta} | {fmt(lm, lsd)} |"
        if teacher is not None:
            dl = diff(lm, base_l) if other else "-"
            gap = (f"{closed(m, base, teacher['miou'])} / {closed(lm, base_l, teacher['lidarseg_miou'])}"
                   if other else "-")
            line += f" {dl} | {gap} |"
        paired = [r["miou"] - base_by_seed[r["seed"]] for r in sorted(rs, key=lambda r: r["seed"])
                  if r["seed"] in base_by_seed and r["miou"] == r["miou"]] if other else []
        pm, psd = ms(paired)
        n_var = sum(r["miou"] == r["miou"] for r in rs)
        clears = bool(m > bar) if other and bar == bar and m == m else None
        verdict = "-" if clears is None else ("yes" if clears else "no") + (f" ({n_var} seed{'s' * (n_var > 1)})"
                                                                             if n_var < n_base else "")
        p_cell = "-" if not paired else (f"{pm:+.2f} ± {psd:.2f}" if psd == psd else f"{pm:+.2f}") + f" ({len(paired)})"
        line += f" {p_cell} | {verdict} |"
        out[name].update(paired_delta=paired, paired_delta_mean=pm, paired_delta_std=psd, clears_2std=clears)
        lines.append(line)
    return "\n".join(lines) + "\n", out


def variant_names(spec: str, variants: dict, groups: dict) -> list[str]:
    """Comma-separated variant and group names -> the variants, groups expanded, each once, in order;
    unknown names stop the command."""
    names = []
    for item in spec.split(","):
        item = item.strip()
        names += groups[item] if item in groups else [item]
    unknown = [n for n in names if n not in variants]
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; known: {sorted(variants)}; groups: {sorted(groups)}")
    return list(dict.fromkeys(names))


def run(args: argparse.Namespace) -> int:
    import torch

    from radocc.engine.run import train
    from radocc.models import load_config

    variants, groups = load_variants(args.variants_file)
    names = variant_names(args.variants, variants, groups)
    b = getattr(args, "baseline", None)
    if b is not None and b not in variants:
        raise SystemExit(f"--baseline {b!r}: no such variant; known: {sorted(variants)} (nothing written)")
    b = b or "baseline"  # a variants file may have none: the table then has no reference row
    pretrained = getattr(args, "pretrain", False)
    if pretrained:  # every student (and the teacher's camera branch) from `radocc pretrain`
        variants = pretrained_variants(variants)
    seeds = [int(s) for s in args.seeds.split(",")]
    world, out = Path(args.world), Path(args.out)
    index = world / "index.json"
    if not index.exists():
        raise FileNotFoundError(f"{index}: no index; run `radocc demo` (it generates the world) or `radocc prepare`")
    eval_index = Path(args.eval_index) if args.eval_index else index
    base = load_config(args.config)
    steps = args.steps or base.train.max_steps
    teacher = Path(args.teacher) if args.teacher else out / "teacher" / "last.ckpt"
    started = time.perf_counter()
    tcfg = shared_teacher_config(base, steps, pretrained, out)
    distilling = any(distils(n, variants) for n in names)
    status = teacher_status(teacher, tcfg, steps) if distilling and not args.teacher and not args.cached_only else None
    if status == "stale":
        aside = set_teacher_aside(teacher)
        print(f"the shared teacher in {teacher.parent} was trained for another config than this sitting's "
              f"(e.g. another preset); kept in {aside}, training a new one", flush=True)
    if distilling and not args.cached_only and (status != "done" if status else not _done(teacher, 1)):
        if pretrained:
            ensure_pretrain(base, {"pretrain": True}, world, out, progress=not args.quiet)
        resume = status == "partial"  # an interrupted teacher of this config goes on
        print(f"{'resuming' if resume else 'training'} the shared teacher ({steps} steps) -> {teacher}", flush=True)
        t0 = time.perf_counter()
        teacher = train(tcfg, str(index), "teacher", teacher.parent, resume=resume, progress=not args.quiet)
        print(f"  teacher trained in {(time.perf_counter() - t0) / 60:.1f} min", flush=True)
    torch.set_num_threads(args.threads)
    plan = [(n, s) for n in names for s in seeds]
    left_out = set()  # --cached-only: runs whose cache is stale (another teacher or pretraining) stay out of the table
    for k, (name, seed) in enumerate(plan):
        if args.cached_only and not is_cached_run(base, name, variants[name], seed, steps, world, out):
            continue
        meta = ensure_run(base, name, variants[name], seed, steps, world, out, teacher, f"[{k + 1}/{len(plan)}] ",
                          progress=not args.quiet, variants=variants, cached_only=args.cached_only)
        if meta is None:
            left_out.add((name, seed))
            continue
        r = ensure_eval(meta, out / "runs" / f"{name}-s{seed}", eval_index, args.split)
        print(f"    mIoU {r['miou']:.2f}  lidarseg {r['lidarseg_miou']:.2f}", flush=True)
    # the table over every cached run of the chosen variants (seeds not asked for this time included),
    # and the baseline's cached runs as the reference row of the deltas even when it was not asked for
    rows: dict[str, list[dict]] = {}
    cost = 0.0
    key = f"{eval_index.resolve()}:{args.split}"
    for name in ([b] if b in variants and b not in names else []) + names:
        for meta_path in sorted((out / "runs").glob(f"{name}-s*/run.json")):
            meta = json.loads(meta_path.read_text())
            if meta.get("variant") != name or key not in meta.get("evals", {}) or (name, meta.get("seed")) in left_out:
                continue
            if not same_config(meta.get("config"), variant_config(base, resolve(variants[name], meta["seed"], out, base),
                                                                  meta["seed"], steps, world)):
                continue  # a run of another preset or length: not comparable
            cost += meta.get("train_seconds", 0.0) + meta["evals"][key].get("eval_seconds", 0.0)
            rows.setdefault(name, []).append(dict(meta["evals"][key], seed=meta["seed"]))
    # the teacher's row when a distiller is in the table (evaluated once, cached beside the teacher)
    t_res = None
    if any(variants[n]["stage"] == "distill" for n in rows) and Path(teacher).exists():
        t_res = teacher_eval(Path(teacher), eval_index, args.split)
    table, summary = summarize(rows, variants, f"{args.split} of {eval_index}", t_res, baseline=b)
    stem = args.table or "ablation"
    (out / f"{stem}.md").write_text(table)
    t_json = None if t_res is None else {"ckpt": str(teacher), "miou": t_res["miou"], "lidarseg": t_res["lidarseg_miou"]}
    (out / f"{stem}.json").write_text(json.dumps({"steps": steps, "split": args.split, "eval_index": str(eval_index),
                                                  "baseline": b, "variants": summary, "teacher": t_json,
                                                  "compute_seconds": cost},
                                                 indent=1))
    if summary:
        from radocc.vis.figures import ablation_figure

        ablation_figure(summary, out / f"{stem}.png", f"{args.split} of {eval_index}", t_json, baseline=b)
    print()
    print(table)
    print(f"this sitting {(time.perf_counter() - started) / 60:.1f} min; all cached runs in the table cost "
          f"{cost / 60:.1f} min of this machine. Table: {out / (stem + '.md')}, figure: {out / (stem + '.png')}")
    return 0


def add_parser(sub: argparse._SubParsersAction) -> None:
    default_file = Path(__file__).resolve().parents[3] / "configs" / "ablations.toml"
    p = sub.add_parser("ablate", help="distillation variants x seeds on the embedded world (cached per run)")
    p.add_argument("--variants", default="main", help="comma-separated variant or group names (configs/ablations.toml)")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--world", default="outputs/demo/world", help="synthetic world with index.json (train split); "
                   "the demo's by default, so the demo's runs are reused")
    p.add_argument("--eval-index", default=None, help="index to evaluate on (default: the world's)")
    p.add_argument("--split", default="val", help="split of the evaluation index, or 'all'")
    p.add_argument("--teacher", default=None, help="frozen teacher checkpoint (default: OUT/teacher, trained if absent)")
    p.add_argument("--out", default="outputs/demo", help="holds teacher/ and runs/ (the demo's by default)")
    p.add_argument("--config", default="tiny")
    p.add_argument("--steps", type=int, default=None,
                   help="training steps per model (default: the preset's; a variant that sets max_steps keeps its own)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--table", default=None, help="table file stem (default: ablation)")
    p.add_argument("--baseline", default=None, help="the variant the table's deltas, pairs and 2-std bar are "
                                                    "taken against (its cached runs join the table; default: baseline)")
    p.add_argument("--variants-file", default=str(default_file))
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--cached-only", action="store_true", help="train nothing: evaluate and tabulate the cached runs")
    p.add_argument("--pretrain", action="store_true", help="every student and the teacher's camera branch start from "
                   "`radocc pretrain` on the world's training images (the preset's [pretrain] table; cached)")
    p.set_defaults(func=run)
