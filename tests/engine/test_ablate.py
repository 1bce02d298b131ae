"""`radocc ablate`: variants x seeds, cached per run, mean/std table."""
import argparse
import json
import math
import re
from pathlib import Path

import pytest

from radocc.commands.ablate import load_variants, run, summarize

VARIANTS = Path(__file__).resolve().parents[2] / "configs" / "ablations.toml"


def test_shipped_variants_cover_the_papers_tables():
    variants, groups = load_variants(VARIANTS)
    for name in ("baseline", "prob_kd", "feature_kd", "bevdistill", "rdc_minus", "rdc", "sad", "rsc", "rdc_rsc",
                 "prob_render", "rdc_rsc_slic"):
        assert name in variants
    assert set(groups["table5"]) == {"baseline", "rdc", "sad", "rsc", "rdc_rsc"}


def test_mistyped_override_is_refused(tmp_path):
    bad = tmp_path / "a.toml"
    bad.write_text('[variants.x]\nstage = "distill"\ntrain = { lambda_rcd = 1.0 }\n')
    with pytest.raises(ValueError, match=r"variants.x.train: unknown field\(s\) \['lambda_rcd'\]"):
        load_variants(bad)


def test_student_overrides_are_checked_and_applied(tmp_path):
    from radocc.commands.ablate import variant_config
    from radocc.models import load_config

    bad = tmp_path / "a.toml"
    bad.write_text('[variants.x]\nstage = "baseline"\nstudent = { lift_upsampel = 4 }\n')
    with pytest.raises(ValueError, match=r"variants.x.student: unknown field\(s\) \['lift_upsampel'\]"):
        load_variants(bad)
    variants, _ = load_variants(VARIANTS)
    cfg = variant_config(load_config("tiny"), variants["baseline_lift4_depth"], 1, 7, tmp_path)
    assert cfg.student.lift_upsample == 4 and cfg.train.lambda_depth == 0.05
    assert cfg.train.seed == 1 and cfg.train.max_steps == 7
    # a variant about training length keeps its own max_steps over the sitting's
    assert variant_config(load_config("study"), variants["baseline_steps1600"], 0, 7, tmp_path).train.max_steps == 1600


def test_summary_is_mean_and_sample_std():
    rows = {"baseline": [{"miou": 10.0, "lidarseg_miou": 5.0, "seed": 0}, {"miou": 12.0, "lidarseg_miou": 7.0, "seed": 1}],
            "rdc": [{"miou": 13.0, "lidarseg_miou": 6.0, "seed": 0}]}
    table, out = summarize(rows, {"baseline": {}, "rdc": {}}, "val")
    assert out["baseline"]["miou_mean"] == 11.0 and out["baseline"]["miou_std"] == pytest.approx(math.sqrt(2))
    assert "| baseline |  | 0,1 | 11.00 ± 1.41 | - |" in table and "| rdc |  | 0 | 13.00 | +2.00 |" in table
    assert "teacher" not in table
    # with the teacher's evaluation: its row, and the share of the baseline-to-teacher gap closed on the means
    table, _ = summarize(rows, {"baseline": {}, "rdc": {}}, "val", {"miou": 15.0, "lidarseg_miou": 8.0})
    assert "| teacher | the frozen LiDAR + camera teacher every distiller learns from | 0 | 15.00 | +4.00 | 8.00 | +2.00 | - |" in table
    assert "| rdc |  | 0 | 13.00 | +2.00 | 6.00 | +0.00 | 50% / 0% |" in table
    assert "| baseline |  | 0,1 | 11.00 ± 1.41 | - | 6.00 ± 1.41 | - | - |" in table
    # a teacher below the baseline (the sparse track's dense Occ3D mIoU) leaves no gap to close
    table, _ = summarize(rows, {"baseline": {}, "rdc": {}}, "val", {"miou": 9.0, "lidarseg_miou": 8.0})
    assert "| rdc |  | 0 | 13.00 | +2.00 | 6.00 | +0.00 | - / 0% |" in table
    # nor one under a point above it (a share of a 0.02 gap printed 21726% in the study_hr table)
    table, _ = summarize(rows, {"baseline": {}, "rdc": {}}, "val", {"miou": 11.9, "lidarseg_miou": 6.5})
    assert "| rdc |  | 0 | 13.00 | +2.00 | 6.00 | +0.00 | - / - |" in table


def test_summary_pairs_seeds_and_says_whether_a_mean_clears_the_baselines_two_std_bar():
    # the study_hr world's dense rows (docs/results.md, twenty-seventh part): baseline 27.90 / 28.40 / 26.47
    # (27.59 ± 1.00, bar 29.59), Hinton KD 29.98 / 29.00 / 28.09 (± 0.95 from these rounded values, 0.94 unrounded),
    # the authors' recipe at seed 0 only
    base = [27.90, 28.40, 26.47]
    rows = {"baseline": [{"miou": v, "lidarseg_miou": 1.0, "seed": s} for s, v in enumerate(base)],
            "prob_kd": [{"miou": v, "lidarseg_miou": 1.0, "seed": s} for s, v in enumerate([29.98, 29.00, 28.09])],
            "authors_r50": [{"miou": 29.67, "lidarseg_miou": 1.0, "seed": 0}],
            "seed9": [{"miou": 40.0, "lidarseg_miou": 1.0, "seed": 9}]}
    table, out = summarize(rows, {n: {} for n in rows}, "val")
    bm = sum(base) / 3
    bsd = math.sqrt(sum((v - bm) ** 2 for v in base) / 2)
    assert f"baseline + 2 std = {bm + 2 * bsd:.2f} ({bm:.2f} + 2 x {bsd:.2f}, 3 seeds)" in table
    assert "baseline + 2 std = 29.59 (27.59 + 2 x 1.00, 3 seeds)" in table
    d = [29.98 - 27.90, 29.00 - 28.40, 28.09 - 26.47]
    assert out["prob_kd"]["paired_delta"] == pytest.approx(d)
    dm = sum(d) / 3
    assert out["prob_kd"]["paired_delta_mean"] == pytest.approx(dm)
    assert out["prob_kd"]["paired_delta_std"] == pytest.approx(math.sqrt(sum((x - dm) ** 2 for x in d) / 2))
    assert "| prob_kd |  | 0,1,2 | 29.02 ± 0.95 | +1.43 | 1.00 ± 0.00 | +1.43 ± 0.76 (3) | no |" in table
    assert out["prob_kd"]["clears_2std"] is False
    # one seed above the bar: said, with its seed count
    assert "| authors_r50 |  | 0 | 29.67 | +2.08 | 1.00 | +1.77 (1) | yes (1 seed) |" in table
    assert out["authors_r50"]["clears_2std"] is True
    # no seed in common with the baseline: no paired delta
    assert "| +12.41 | 1.00 | - | yes (1 seed) |" in table and out["seed9"]["paired_delta"] == []
    assert "| baseline |  | 0,1,2 | 27.59 ± 1.00 | - | 1.00 ± 0.00 | - | - |" in table
    # a single baseline seed has no std: no bar, no verdict
    table, out = summarize({"baseline": rows["baseline"][:1], "prob_kd": rows["prob_kd"]}, {"baseline": {}, "prob_kd": {}}, "val")
    assert "2 std =" not in table and out["prob_kd"]["clears_2std"] is None
    assert "| +2.08 (1) | - |" in table


def test_summary_takes_its_deltas_pairs_and_bar_against_the_named_baseline(tmp_path):
    # the progressive-resizing regime (docs/results.md, thirty-sixth part): baseline_coarse50 28.74 / 29.76 / 28.91
    # (29.14 ± 0.55; bar 30.23 unrounded, the part's 30.24 from the rounded values), Hinton KD in that regime 31.40 at
    # seed 0; no variant named "baseline" in the table
    rows = {"baseline_coarse50": [{"miou": v, "lidarseg_miou": 1.0, "seed": s} for s, v in enumerate([28.74, 29.76, 28.91])],
            "prob_kd_coarse50": [{"miou": 31.40, "lidarseg_miou": 1.0, "seed": 0}]}
    table, out = summarize(rows, {n: {} for n in rows}, "val", baseline="baseline_coarse50")
    assert "baseline_coarse50 + 2 std = 30.23 (29.14 + 2 x 0.55, 3 seeds)" in table
    assert "| Δ vs baseline_coarse50 |" in table
    assert "| prob_kd_coarse50 |  | 0 | 31.40 | +2.26 | 1.00 | +2.66 (1) | yes (1 seed) |" in table
    assert "| baseline_coarse50 |  | 0,1,2 | 29.14 ± 0.55 | - | 1.00 ± 0.00 | - | - |" in table
    # taken against "baseline", which is not in the table: no delta, no pair, no bar
    table, out = summarize(rows, {n: {} for n in rows}, "val")
    assert "2 std =" not in table and out["prob_kd_coarse50"]["paired_delta"] == []
    # a --baseline that names no variant: refused before anything is read or written
    args = argparse.Namespace(variants="baseline", seeds="0", world=str(tmp_path / "w"), eval_index=None, split="val",
                              teacher=None, out=str(tmp_path / "o"), config="tiny", steps=1, threads=1, table=None,
                              variants_file=str(VARIANTS), quiet=True, cached_only=True, baseline="nope")
    with pytest.raises(SystemExit, match="--baseline 'nope': no such variant"):
        run(args)
    assert list(tmp_path.iterdir()) == []


def test_teacher_evaluation_is_cached_beside_it_until_it_or_the_index_changes(tmp_path, monkeypatch):
    import os

    import radocc.engine.run as engine_run
    from radocc.commands.ablate import teacher_eval

    calls = []

    def fake(ckpt, index, split, rayiou=False, progress=True):
        calls.append((index, rayiou))
        return {"miou": 30.0 + len(calls), "lidarseg_miou": 20.0, **({"rayiou": {"rayiou": 1.0}} if rayiou else {})}

    monkeypatch.setattr(engine_run, "evaluate", fake)
    t = tmp_path / "teacher" / "last.ckpt"
    t.parent.mkdir()
    t.write_bytes(b"x")
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert teacher_eval(t, a, "val")["miou"] == 31.0
    assert teacher_eval(t, a, "val")["miou"] == 31.0 and len(calls) == 1  # cached in teacher/eval-val.json
    assert teacher_eval(t, b, "val")["miou"] == 32.0 and calls[-1][0] == str(b.resolve())  # another index
    assert teacher_eval(t, a, "val", rayiou=True)["miou"] == 33.0  # RayIoU asked, none cached
    assert teacher_eval(t, a, "val")["rayiou"] == {"rayiou": 1.0} and len(calls) == 3  # a superset serves
    os.utime(t, ns=(t.stat().st_atime_ns, t.stat().st_mtime_ns + 10**9))
    assert teacher_eval(t, a, "val")["miou"] == 34.0  # a new checkpoint
    assert calls[-1] == (str(a.resolve()), False)


def test_ablation_figure_draws_the_means_of_the_summary(tmp_path):
    from radocc.vis.figures import ablation_figure

    rows = {"baseline": [{"miou": 10.0, "lidarseg_miou": 5.0, "seed": 0}, {"miou": 12.0, "lidarseg_miou": 7.0, "seed": 1}],
            "rdc": [{"miou": 13.0, "lidarseg_miou": 6.0, "seed": 0}, {"miou": float("nan"), "lidarseg_miou": 9.0, "seed": 1}]}
    _, summary = summarize(rows, {"baseline": {}, "rdc": {}}, "val")
    assert summary["rdc"]["lidarseg"] == [6.0, 9.0]
    drawn = ablation_figure(summary, tmp_path / "a.png")
    assert drawn["miou"] == [11.0, 13.0]  # an undefined mIoU (nan) is left out of its mean, as in the table
    assert drawn["lidarseg"] == [6.0, 7.5]
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the teacher's line does not move the means drawn
    assert ablation_figure(summary, tmp_path / "t.png", teacher={"miou": 20.0, "lidarseg": 9.0}) == drawn



@pytest.fixture(scope="module")
def world(tiny_world):
    return tiny_world

@pytest.mark.slow
def test_ablate_runs_caches_and_tabulates(world, tmp_path, capsys):
    cfg = tmp_path / "cfg.toml"
    cfg.write_text((VARIANTS.parent / "tiny.toml").read_text().replace('image_size = [64, 176]', 'image_size = [32, 88]')
                   .replace("num_rays = 4096", "num_rays = 256"))
    args = argparse.Namespace(variants="baseline,rsc", seeds="0,1", world=str(world), eval_index=None, split="val",
                              teacher=None, out=str(tmp_path / "abl"), config=str(cfg), steps=2, threads=2, table=None,
                              variants_file=str(VARIANTS), quiet=True, cached_only=False)
    assert run(args) == 0
    first = capsys.readouterr().out
    assert first.count(": training (") == 4
    meta = json.loads((tmp_path / "abl" / "runs" / "rsc-s1" / "run.json").read_text())
    assert json.loads(meta["config"])["train"]["lambda_rdc"] == 0.0 and json.loads(meta["config"])["train"]["seed"] == 1
    # a second sitting reuses every run and evaluation, and the table is the same
    table = (tmp_path / "abl" / "ablation.md").read_text()
    assert (tmp_path / "abl" / "ablation.png").read_bytes()[:4] == b"\x89PNG"  # the figure beside the table
    assert "| teacher |" in table  # a distiller is in the table: the teacher's row, evaluated once
    t_eval = tmp_path / "abl" / "teacher" / "eval-val.json"
    seen = t_eval.stat().st_mtime_ns
    assert run(args) == 0
    second = capsys.readouterr().out
    assert ": training (" not in second and second.count(": cached") == 4
    assert (tmp_path / "abl" / "ablation.md").read_text() == table and t_eval.stat().st_mtime_ns == seen
    # a new teacher invalidates the distilled runs, not the baselines
    import os

    t = tmp_path / "abl" / "teacher" / "last.ckpt"
    os.utime(t, ns=(t.stat().st_atime_ns, t.stat().st_mtime_ns + 10**9))
    assert run(argparse.Namespace(**dict(vars(args), seeds="0"))) == 0
    third = capsys.readouterr().out
    assert "rsc seed 0: the teacher changed" in third and "baseline seed 0: cached" in third
    summary = json.loads((tmp_path / "abl" / "ablation.json").read_text())
    assert summary["variants"]["baseline"]["seeds"] == [0, 1] and len(summary["variants"]["rsc"]["miou"]) == 2
    # a variant that starts from another variant's run: that run is reused, the new one records init_from
    ft = argparse.Namespace(**dict(vars(args), variants="baseline_ft", seeds="0"))
    assert run(ft) == 0
    fourth = capsys.readouterr().out
    assert "baseline seed 0: cached" in fourth and "baseline_ft seed 0: training (" in fourth
    meta = json.loads((tmp_path / "abl" / "runs" / "baseline_ft-s0" / "run.json").read_text())
    assert json.loads(meta["config"])["train"]["init_from"] == str(tmp_path / "abl" / "runs" / "baseline-s0" / "last.ckpt")
    assert run(ft) == 0 and "baseline_ft seed 0: cached" in capsys.readouterr().out
    # the table of a sitting without the baseline still has its cached runs as the reference row
    summary = json.loads((tmp_path / "abl" / "ablation.json").read_text())
    assert list(summary["variants"]) == ["baseline", "baseline_ft"] and summary["variants"]["baseline"]["seeds"] == [0, 1]
    assert summary["baseline"] == "baseline"  # the reference row the deltas were taken against


def test_init_must_name_a_variant_without_its_own_init(tmp_path):
    bad = tmp_path / "a.toml"
    bad.write_text('[variants.a]\nstage = "baseline"\n[variants.b]\nstage = "distill"\ninit = "c"\n')
    with pytest.raises(ValueError, match="init must name a variant"):
        load_variants(bad)
    bad.write_text('[variants.a]\nstage = "baseline"\ninit = "b"\n[variants.b]\nstage = "baseline"\ninit = "a"\n')
    with pytest.raises(ValueError, match="init must name a variant"):
        load_variants(bad)


def _one_epoch_args(world, tmp_path, train_extra=""):
    """`radocc ablate` arguments for one variant, base_e1: a baseline trained for one pass over the split."""
    cfg = tmp_path / "cfg.toml"
    cfg.write_text((VARIANTS.parent / "tiny.toml").read_text().replace('image_size = [64, 176]', 'image_size = [32, 88]')
                   .replace("num_rays = 4096", "num_rays = 256" + train_extra))
    variants = tmp_path / "v.toml"
    variants.write_text('[variants.base_e1]\nstage = "baseline"\ntrain = { epochs = 1 }\n')
    return argparse.Namespace(variants="base_e1", seeds="0", world=str(world), eval_index=None, split="val",
                              teacher=None, out=str(tmp_path / "abl"), config=str(cfg), steps=1, threads=2, table=None,
                              variants_file=str(variants), quiet=True, cached_only=False)


@pytest.mark.slow
def test_epoch_variant_is_done_only_at_its_resolved_length(world, tmp_path, capsys):
    import torch

    n_train = len(json.loads((world / "index.json").read_text())["splits"]["train"])
    assert n_train > 1  # so the resolved length differs from --steps 1
    args = _one_epoch_args(world, tmp_path)
    assert run(args) == 0
    assert f"base_e1 seed 0: training (baseline, {n_train} steps)" in capsys.readouterr().out
    ckpt = tmp_path / "abl" / "runs" / "base_e1-s0" / "last.ckpt"
    assert torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"] == n_train
    assert run(args) == 0 and "base_e1 seed 0: cached" in capsys.readouterr().out
    # a checkpoint short of the resolved length (an interrupted run) is trained again, not reused
    state = torch.load(ckpt, map_location="cpu", weights_only=True)
    state["global_step"] = n_train - 1
    torch.save(state, ckpt)
    assert run(args) == 0 and f"base_e1 seed 0: training (baseline, {n_train} steps)" in capsys.readouterr().out


@pytest.mark.slow
def test_epoch_variant_that_skips_bad_samples_is_cached_at_the_length_it_trained(world, tmp_path, capsys):
    import torch

    idx = json.loads((world / "index.json").read_text())
    n_train = len(idx["splits"]["train"])
    assert n_train >= 2  # one stays good
    bad = tmp_path / "trunc.npz"
    bad.write_bytes(b"PK\x03\x04 truncated")
    idx["splits"]["train"][0]["occ3d"] = str(bad)
    shortened = tmp_path / "w"
    shortened.mkdir()
    (shortened / "index.json").write_text(json.dumps(idx))
    args = _one_epoch_args(shortened, tmp_path, "\nskip_bad_samples = true")  # in [train]: the shared teacher skips too
    assert run(args) == 0
    assert f"base_e1 seed 0: training (baseline, up to {n_train} steps, less the bad samples skipped)" in capsys.readouterr().out
    ckpt = tmp_path / "abl" / "runs" / "base_e1-s0" / "last.ckpt"
    assert torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"] == n_train - 1
    # before, the rerun compared n_train - 1 steps with the full split's n_train and trained it again
    assert run(args) == 0 and "base_e1 seed 0: cached" in capsys.readouterr().out


def test_pretrain_variants_share_one_pretraining_per_backbone(tmp_path):
    from radocc.commands.ablate import variant_config, with_pretrain
    from radocc.models import load_config

    base = load_config("tiny")
    variants, groups = load_variants(VARIANTS)
    a = variant_config(base, with_pretrain(variants["baseline_pt"], base, tmp_path), 0, 5, tmp_path)
    b = variant_config(base, with_pretrain(variants["baseline_pt_lift4_depth"], base, tmp_path), 0, 5, tmp_path)
    assert a.student.pretrained == b.student.pretrained  # the lift and the depth loss do not change the backbone's task
    assert Path(a.student.pretrained).parent.parent == tmp_path / "pretrain"
    assert variant_config(base, variants["baseline"], 0, 5, tmp_path).student.pretrained is None
    longer = with_pretrain(dict(variants["baseline_pt"], pretrain={"steps": 7}), base, tmp_path)
    other = with_pretrain(dict(variants["baseline_pt"], student={"backbone": "resnet34"}), base, tmp_path)
    paths = {a.student.pretrained, longer["student"]["pretrained"], other["student"]["pretrained"]}
    assert len(paths) == 3
    assert set(groups["pretrain"]) >= {"baseline", "baseline_pt"}
    bad = tmp_path / "a.toml"
    bad.write_text('[variants.x]\nstage = "baseline"\npretrain = { stpes = 3 }\n')
    with pytest.raises(ValueError, match=r"variants.x.pretrain: unknown field\(s\) \['stpes'\]"):
        load_variants(bad)


@pytest.mark.slow
def test_study_pretrains_once_for_the_teacher_and_every_student(world, tmp_path, capsys):
    """`radocc study` (= `radocc ablate --pretrain` on the study world): one pretraining, loaded by each
    student and by the teacher's camera branch, the teacher trained only once a distiller needs it; a
    sitting with everything cached trains nothing."""
    from radocc.cli import main
    from radocc.engine.run import load_checkpoint

    cfg = tmp_path / "study.toml"
    cfg.write_text(re.sub(r"image_size = \[\d+, \d+\]", "image_size = [32, 88]", (VARIANTS.parent / "study.toml").read_text())
                   .replace("num_rays = 4096", "num_rays = 256") + "\n[pretrain]\nsteps = 2\nbatch_size = 2\nwarmup_iters = 1\n")
    out = tmp_path / "study"
    argv = ["study", "--world", str(world), "--out", str(out), "--config", str(cfg), "--variants", "baseline",
            "--seeds", "0", "--steps", "2", "--quiet"]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert "about" in first.splitlines()[0] and "min on the reference 2-core CPU" in first.splitlines()[0]
    assert "(pretrain, baseline)" in first.splitlines()[0]  # no teacher in the estimate
    assert not (out / "teacher").exists()  # no distiller in the sitting: no teacher trained
    (pre,) = list((out / "pretrain").glob("*/last.ckpt"))
    scfg, _, _ = load_checkpoint(out / "runs" / "baseline-s0" / "last.ckpt")
    assert scfg.student.pretrained == str(pre)
    assert scfg.student.decoder == "bev_unet" and scfg.student.neck_stride == 8
    # a distiller joins: the teacher is trained from the same pretraining, the baseline is reused
    argv[argv.index("baseline")] = "baseline,rsc"
    assert main(argv) == 0
    second = capsys.readouterr().out
    assert "(teacher, distill)" in second.splitlines()[0] and "pretraining" not in second
    assert "baseline seed 0: cached" in second and "rsc seed 0: training" in second
    tcfg, _, _ = load_checkpoint(out / "teacher" / "last.ckpt")
    assert tcfg.teacher.pretrained == str(pre) and list((out / "pretrain").glob("*/last.ckpt")) == [pre]
    assert main(argv) == 0
    third = capsys.readouterr().out
    assert "rsc seed 0: cached" in third and "training" not in third and "pretraining" not in third
    # --cached-only tabulates what is cached and trains nothing: seed 1 (never trained) is left out
    table = (out / "study.md").read_text()
    assert main(argv[:argv.index("--seeds") + 1] + ["0,1"] + argv[argv.index("--seeds") + 2:] + ["--cached-only"]) == 0
    fourth = capsys.readouterr().out
    assert "nothing trained" in fourth.splitlines()[0] and "training" not in fourth
    assert not (out / "runs" / "rsc-s1").exists() and (out / "study.md").read_text() == table
    # a new teacher makes the distilled run stale: --cached-only leaves it out of the table, retrains nothing
    import os

    t = out / "teacher" / "last.ckpt"
    os.utime(t, ns=(t.stat().st_atime_ns, t.stat().st_mtime_ns + 10**9))
    assert main(argv + ["--cached-only"]) == 0
    fifth = capsys.readouterr().out
    assert "rsc seed 0: no cached run of this sitting's config and teacher; left out (--cached-only)" in fifth
    assert "training" not in fifth and "baseline seed 0: cached" in fifth
    assert list(json.loads((out / "study.json").read_text())["variants"]) == ["baseline"]


def test_study_cached_only_without_a_world_is_refused(tmp_path):
    from radocc.cli import main

    with pytest.raises(SystemExit, match="no world to tabulate"):
        main(["study", "--out", str(tmp_path / "s"), "--cached-only", "--quiet"])
    assert not (tmp_path / "s").exists()


def test_a_cached_pretraining_of_another_world_is_refused(tmp_path):
    from radocc.commands.ablate import check_pretrain_world

    folder = tmp_path / "pretrain" / "abc"
    check_pretrain_world(folder, tmp_path / "world_a")  # first use: records the world
    assert (folder / "world.txt").read_text().strip() == str((tmp_path / "world_a").resolve())
    check_pretrain_world(folder, tmp_path / "world_a")  # the same world: fine
    with pytest.raises(ValueError, match="holds a pretraining on the world .*world_a, not on .*world_b"):
        check_pretrain_world(folder, tmp_path / "world_b")
    assert (folder / "world.txt").read_text().strip().endswith("world_a")  # nothing changed


def test_a_teacher_of_another_preset_is_set_aside_not_reused(tmp_path):
    """The shared teacher is cached by its config: one trained for another image size (another preset)
    is kept beside, under its stamp, and the sitting counts a teacher to train; the current one is kept;
    an interrupted one of the current config is not done (the sitting resumes it)."""
    import dataclasses

    import torch

    from radocc.commands.ablate import set_teacher_aside, shared_teacher_config, teacher_status
    from radocc.commands.study import stages_to_run
    from radocc.models import load_config

    base, out = load_config("study"), tmp_path / "study"
    tcfg = shared_teacher_config(base, 800, True, out)
    assert tcfg.train.max_steps == 800 and tcfg.train.seed == 0
    assert tcfg.teacher.pretrained.startswith(str(out / "pretrain")) and tcfg.teacher.pretrained.endswith("last.ckpt")
    teacher = out / "teacher" / "last.ckpt"
    teacher.parent.mkdir(parents=True)
    torch.save({"hyper_parameters": {"config": dataclasses.asdict(tcfg), "stage": "teacher"}, "global_step": 800}, teacher)
    assert teacher_status(teacher, tcfg, 800) == "done"
    variants, _ = load_variants(VARIANTS)
    world = tmp_path / "world"
    assert "teacher" not in [k for k, _ in stages_to_run(base, ["prob_kd"], variants, ["0"], out, world, 800)]
    other = dataclasses.replace(tcfg, student=dataclasses.replace(tcfg.student, image_size=(32, 88)))
    assert teacher_status(teacher, other, 800) == "stale"
    assert teacher_status(teacher, shared_teacher_config(base, 400, True, out), 400) == "stale"  # another length
    assert "teacher" in [k for k, _ in stages_to_run(base, ["prob_kd"], variants, ["0"], out, world, 400)]
    assert teacher_status(tmp_path / "missing.ckpt", tcfg, 800) == "missing"
    torch.save({"hyper_parameters": {"config": dataclasses.asdict(tcfg), "stage": "teacher"}, "global_step": 300},
               tmp_path / "partial.ckpt")  # an interrupted teacher: its config, 300 of 800 steps
    assert teacher_status(tmp_path / "partial.ckpt", tcfg, 800) == "partial"
    aside = set_teacher_aside(teacher)
    assert not teacher.exists() and (aside / "last.ckpt").exists() and aside.name.startswith("teacher-")
    assert teacher_status(aside / "last.ckpt", tcfg, 800) == "done"  # moved whole, nothing lost


def test_study_estimates_every_variant_from_a_measured_stage_time():
    from radocc.commands.study import STAGE_MINUTES, _stage_kind

    variants, _ = load_variants(VARIANTS)
    kinds = {n: _stage_kind(v) for n, v in variants.items()}
    assert set(kinds.values()) <= set(STAGE_MINUTES)
    assert kinds["authors_r50"] == "distill_authors" and kinds["prob_kd"] == "distill" and kinds["baseline_ema"] == "baseline"


def test_study_estimate_counts_each_pretraining_and_a_variants_own_length(tmp_path):
    """A variant with its own [pretrain] table needs its own pretraining even where the preset's is
    cached; a variant of its own length counts in proportion to the preset's; the teacher (and its
    pretraining) only where a variant distils and no teacher checkpoint is given."""
    from radocc.commands.ablate import pretrain_ckpt
    from radocc.commands.study import stages_to_run
    from radocc.models import load_config

    variants, _ = load_variants(VARIANTS)
    base = load_config("study")
    world, out = tmp_path / "world", tmp_path / "out"
    preset_ckpt = pretrain_ckpt(base, {"pretrain": True}, out)[1]
    preset_ckpt.parent.mkdir(parents=True)
    preset_ckpt.write_bytes(b"")  # the preset's pretraining cached
    assert stages_to_run(base, ["baseline"], variants, ["0"], out, world) == [("world", 1), ("baseline", 1.0)]
    per = base.train.max_steps
    # `radocc study --steps`: a run of twice the preset's steps counts twice; a variant's own max_steps stay its own
    assert stages_to_run(base, ["baseline", "baseline_img96"], variants, ["0"], out, world, 2 * per) == [
        ("world", 1), ("baseline", 2.0), ("baseline", 800 / per)]
    # baseline_ptdepth: its own [pretrain] table; baseline_img96: the preset's pretraining (cached), 800 steps;
    # baseline_steps1600: the former preset's 64 x 176 images, so a pretraining of its own, 1600 steps
    assert stages_to_run(base, ["baseline_ptdepth", "baseline_img96", "baseline_steps1600"], variants, ["0"], out, world) == [
        ("world", 1), ("pretrain", 1), ("pretrain", 1), ("baseline", 800 / per), ("baseline", 800 / per),
        ("baseline", 1600 / per)]
    preset_ckpt.unlink()
    assert stages_to_run(base, ["prob_kd"], variants, ["0", "1"], out, world) == [
        ("world", 1), ("pretrain", 1), ("teacher", 1), ("distill", 1.0), ("distill", 1.0)]
    # a teacher checkpoint given (radocc study --teacher): no teacher stage, the students' pretraining still
    assert stages_to_run(base, ["prob_kd"], variants, ["0", "1"], out, world, teacher=str(tmp_path / "t.ckpt")) == [
        ("world", 1), ("pretrain", 1), ("distill", 1.0), ("distill", 1.0)]


def test_study_estimate_scales_by_the_runs_cached_on_this_machine(tmp_path):
    """The time printed up front is rescaled by how long this machine took for the runs already
    cached: per stage kind, the median over its finished runs of measured / expected minutes, each
    run's expected time from its kind and its own steps (a kind without runs at the median of all);
    resumed runs, unknown variants and unreadable files are left out."""
    import json

    from radocc.commands.study import STAGE_MINUTES, local_minutes, measured_speed

    variants, _ = load_variants(VARIANTS)
    assert measured_speed(tmp_path, variants, 1100) is None

    def run(name, minutes, steps=1100, **extra):
        d = tmp_path / "runs" / f"{name}-s0"
        d.mkdir(parents=True)
        meta = {"config": json.dumps({"train": {"max_steps": steps}}), "variant": name, "seed": 0,
                "train_seconds": minutes * 60, **extra}
        (d / "run.json").write_text(json.dumps(meta))

    run("baseline", 2.0 * STAGE_MINUTES["baseline"])                  # 2.0x
    run("prob_kd", 1.5 * STAGE_MINUTES["distill"])                    # 1.5x
    run("authors_r50", 3.0 * STAGE_MINUTES["distill_authors"] / 2, steps=550)  # 3.0x at half the steps
    run("baseline_ema", 0.1, resumed_at_step=1000)                    # only its last sitting timed: left out
    run("no_such_variant", 1.0)
    (tmp_path / "runs" / "broken-s0").mkdir()
    (tmp_path / "runs" / "broken-s0" / "run.json").write_text("{not json")
    speed = measured_speed(tmp_path, variants, 1100)
    assert set(speed) == {"baseline", "distill", "distill_authors", "all"}
    assert speed["baseline"] == (2.0, 1) and speed["distill"] == (1.5, 1)
    assert speed["distill_authors"][1] == 1 and abs(speed["distill_authors"][0] - 3.0) < 1e-12
    assert speed["all"][1] == 3 and abs(speed["all"][0] - 2.0) < 1e-12
    # each stage at its own kind's ratio; a kind with no run cached (the teacher) at the median of all
    todo = [("distill", 1.0), ("distill_authors", 0.5), ("teacher", 1)]
    want = 1.5 * STAGE_MINUTES["distill"] + 3.0 * STAGE_MINUTES["distill_authors"] / 2 + 2.0 * STAGE_MINUTES["teacher"]
    assert abs(local_minutes(todo, speed) - want) < 1e-9


def test_an_interrupted_run_resumes_from_its_checkpoint(tmp_path, monkeypatch, capsys):
    """`radocc ablate` / `study` continue a run killed mid-way (train(resume=True), which the engine
    tests check gives the uninterrupted run's weights) instead of training it anew."""
    import torch

    import radocc.engine.run as engine_run
    from radocc.commands.ablate import ensure_run
    from radocc.models import load_config

    base = load_config("tiny")
    calls = []

    def killed(cfg, index, stage, out, teacher_ckpt=None, progress=True, resume=False):
        calls.append(resume)
        torch.save({"global_step": 3}, out / "last.ckpt")
        raise KeyboardInterrupt

    def finishing(cfg, index, stage, out, teacher_ckpt=None, progress=True, resume=False):
        calls.append(resume)
        torch.save({"global_step": cfg.train.max_steps}, out / "last.ckpt")
        return out / "last.ckpt"

    variant = {"stage": "baseline"}
    monkeypatch.setattr(engine_run, "train", killed)
    with pytest.raises(KeyboardInterrupt):
        ensure_run(base, "baseline", variant, 0, 8, tmp_path / "world", tmp_path, tmp_path / "t.ckpt", progress=False)
    assert (tmp_path / "runs" / "baseline-s0" / "partial.json").exists()
    monkeypatch.setattr(engine_run, "train", finishing)
    meta = ensure_run(base, "baseline", variant, 0, 8, tmp_path / "world", tmp_path, tmp_path / "t.ckpt", progress=False)
    assert calls == [False, True] and meta["resumed_at_step"] == 3
    assert "training (baseline, 8 steps, resuming at step 3)" in capsys.readouterr().out
    assert not (tmp_path / "runs" / "baseline-s0" / "partial.json").exists()
    # another config (another seed's run dir aside, here: another length) does not resume a foreign checkpoint
    torch.save({"global_step": 3}, tmp_path / "runs" / "baseline-s0" / "last.ckpt")
    (tmp_path / "runs" / "baseline-s0" / "run.json").unlink()
    (tmp_path / "runs" / "baseline-s0" / "partial.json").write_text('{"config": "other", "teacher_stamp": null}')
    ensure_run(base, "baseline", variant, 0, 8, tmp_path / "world", tmp_path, tmp_path / "t.ckpt", progress=False)
    assert calls[-1] is False
    # a run interrupted before a config field was added (its partial.json lacks it) resumes: the field's default
    # is what it ran with
    import dataclasses
    import json

    from radocc.commands.ablate import variant_config

    cfg = json.loads(json.dumps(dataclasses.asdict(variant_config(base, variant, 0, 8, tmp_path / "world"))))
    del cfg["student"]["channels_last"]
    torch.save({"global_step": 5}, tmp_path / "runs" / "baseline-s0" / "last.ckpt")
    (tmp_path / "runs" / "baseline-s0" / "run.json").unlink()
    (tmp_path / "runs" / "baseline-s0" / "partial.json").write_text(json.dumps({"config": json.dumps(cfg), "teacher_stamp": None}))
    meta = ensure_run(base, "baseline", variant, 0, 8, tmp_path / "world", tmp_path, tmp_path / "t.ckpt", progress=False)
    assert calls[-1] is True and meta["resumed_at_step"] == 5
