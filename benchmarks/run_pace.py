"""Seconds a step in parts of one finished training run, from the wall times of its TensorBoard log (Lightning logs
``train/loss`` every 10 steps): e.g. a progressive-resizing run's coarse phase against its full-size phase, measured
in the same run, so a machine whose speed drifts from day to day moves both alike.

    python benchmarks/run_pace.py outputs/study_hr_1600/runs/baseline_coarse50-s0 --ranges 100-790,810-1590 [--json out.json]

Each range ``a-b`` is timed from the first logged step >= a to the first logged step >= b (checkpoint writes, every
100 steps, included). The ratio printed is each range's seconds a step over the first range's.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def step_times(run_dir: Path) -> tuple[list[int], list[float]]:
    """(steps, wall times) of ``train/loss`` in the run's newest TensorBoard event file."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted(run_dir.glob("tb/**/events.out.tfevents.*"), key=lambda p: p.stat().st_mtime)
    if not files:
        raise SystemExit(f"benchmarks/run_pace.py: no TensorBoard events under {run_dir}/tb")
    acc = EventAccumulator(str(files[-1]))
    acc.Reload()
    events = acc.Scalars("train/loss")
    return [e.step for e in events], [e.wall_time for e in events]


def pace(steps: list[int], times: list[float], a: int, b: int) -> float:
    """Seconds a step from the first logged step >= a to the first logged step >= b."""
    i = next((k for k, s in enumerate(steps) if s >= a), None)
    j = next((k for k, s in enumerate(steps) if s >= b), None)
    if i is None or j is None or steps[j] <= steps[i]:
        raise SystemExit(f"benchmarks/run_pace.py: range {a}-{b} is not inside the logged steps {steps[0]}..{steps[-1]}")
    return (times[j] - times[i]) / (steps[j] - steps[i])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="a training run's folder (radocc train --out, or OUT/runs/<variant>-s<seed>)")
    ap.add_argument("--ranges", required=True, help="comma-separated step ranges a-b; the first is the ratio's base")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    steps, times = step_times(Path(args.run))
    ranges = [tuple(int(v) for v in r.split("-")) for r in args.ranges.split(",") if r.strip()]
    secs = {f"{a}-{b}": pace(steps, times, a, b) for a, b in ranges}
    base = next(iter(secs.values()))
    print(f"{args.run}: logged steps {steps[0]}..{steps[-1]}")
    print("| steps | s a step | ratio |\n| --- | ---: | ---: |")
    for k, v in secs.items():
        print(f"| {k} | {v:.3f} | {v / base:.2f} |")
    report({"benchmark": "run_pace", "run": args.run, "seconds": secs,
            "ratio": {k: v / base for k, v in secs.items()}}, args.json)


if __name__ == "__main__":
    main()
