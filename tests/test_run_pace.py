"""benchmarks/run_pace.py: seconds a step over parts of a run, from a TensorBoard log Lightning wrote."""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from run_pace import main, pace  # noqa: E402


def test_pace_by_hand():
    steps = [9, 19, 29, 39, 49]
    times = [100.0, 101.0, 102.0, 104.0, 106.0]  # 0.1 s a step, then 0.2
    assert pace(steps, times, 9, 29) == pytest.approx(0.1)
    assert pace(steps, times, 30, 49) == pytest.approx(0.2)  # from the first logged step >= 30: 39
    with pytest.raises(SystemExit, match="not inside"):
        pace(steps, times, 40, 60)


def test_reads_a_tensorboard_log(tmp_path, capsys):
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(str(tmp_path / "tb" / "version_0"))
    for k, s in enumerate(range(9, 60, 10)):
        w.add_scalar("train/loss", 1.0, global_step=s, walltime=1000.0 + (0.5 * k * 10 if s < 30 else 10 + (k - 2) * 2.5))
    w.close()
    main([str(tmp_path), "--ranges", "9-29,29-59"])
    out = capsys.readouterr().out
    assert "| 9-29 | 0.500 | 1.00 |" in out and "| 29-59 | 0.250 | 0.50 |" in out
