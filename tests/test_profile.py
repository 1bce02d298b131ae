"""`radocc profile`: presets side by side in one run, top operators, JSON."""
import json
import re
from pathlib import Path

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _small(tmp_path, name):
    text = re.sub(r"image_size = \[\d+, \d+\]", "image_size = [32, 88]", (CONFIGS / f"{name}.toml").read_text())
    text = text.replace("lower = [-20.0, -20.0, -1.0]", "lower = [-8.0, -8.0, -1.0]").replace(
        "upper = [20.0, 20.0, 5.4]", "upper = [8.0, 8.0, 2.2]")
    p = tmp_path / f"{name}.toml"
    p.write_text(text)
    return str(p)


def test_profile_measures_presets_side_by_side(tmp_path, capsys):
    from radocc.cli import main

    a, b = _small(tmp_path, "study"), _small(tmp_path, "tpv_tiny")
    assert main(["profile", "--config", f"{a},{b}", "--repeats", "1", "--rays", "256", "--ops", "3", "--json"]) == 0
    out = capsys.readouterr().out
    rows = json.loads(out.strip().splitlines()[-1])
    assert set(rows) == {a, b} and all(len(r) == 3 for r in rows.values())
    ratio = rows[b][0]["train_s"] / rows[a][0]["train_s"]
    assert f"({ratio:.2f}x {a})" in out  # the side-by-side line: each student step against the first preset's
    assert out.count("top operators (torch.profiler, 3 steps)") == 2 and "Self CPU" in out


def test_profile_times_each_preset_at_each_precision(tmp_path, capsys, monkeypatch):
    # the CLI's side by side over presets x precisions, on a stand-in for the timing itself: bfloat16 has no
    # native kernels on an AVX2 CPU, where one real bf16 profile of even a 16 x 48 preset took ~35 s; the bf16
    # forward passes themselves are tested in tests/engine/test_precision.py
    from radocc.cli import main
    from radocc.commands import profile as prof

    a = _small(tmp_path, "study")
    assert main(["profile", "--config", a, "--precision", "16-mixed", "--repeats", "1"]) == 2  # the real one refuses
    assert "precision must be one of ('32', 'bf16-mixed'), got '16-mixed'" in capsys.readouterr().out
    calls = []

    def fake(config, repeats, num_rays, threads, precision):
        calls.append((config, repeats, num_rays, precision))
        s = {"32": 0.5, "bf16-mixed": 0.2}[precision]
        return [{"model": m, "train_s": s * k, "infer_s": s, "params_m": 1.0} for k, m in
                enumerate(("student (baseline)", "teacher", "student + distillation"), 1)]

    monkeypatch.setattr(prof, "profile", fake)
    assert main(["profile", "--config", a, "--precision", "32,bf16-mixed", "--repeats", "1", "--rays", "256", "--json"]) == 0
    out = capsys.readouterr().out
    assert calls == [(a, 1, 256, "32"), (a, 1, 256, "bf16-mixed")]
    rows = json.loads(out.strip().splitlines()[-1])
    assert list(rows) == [f"{a}@32", f"{a}@bf16-mixed"] and all(len(r) == 3 for r in rows.values())
    assert f"student training step, measured in this run: {a}@32 0.500 s (1.00x {a}@32); {a}@bf16-mixed 0.200 s (0.40x {a}@32)" in out
    assert f"| Model ({a}@bf16-mixed) |" in out and "| student + distillation | 0.60 | 0.20 | 1.00M |" in out


def test_profile_times_only_the_models_asked(tmp_path):
    # benchmarks/train_step.py asks for the student row alone: no teacher is built or timed
    import pytest

    from radocc.commands.profile import profile

    a = _small(tmp_path, "study")
    rows = profile(a, repeats=1, num_rays=256, models=("student",))
    assert [r["model"] for r in rows] == ["student (baseline)"] and rows[0]["train_s"] > 0 and rows[0]["infer_s"] > 0
    rows = profile(a, repeats=1, num_rays=256, models=("distill", "teacher"))
    assert [r["model"] for r in rows] == ["student + distillation", "teacher"] and rows[0]["infer_s"] > 0
    with pytest.raises(ValueError, match="models must be a non-empty subset"):
        profile(a, models=("students",))
