"""The student's training step with its backbone + neck in the channels-last memory format ([student]
channels_last) against the same step in NCHW, side by side in one process: the same weights, the same random
inputs of the preset's size (``radocc profile``'s: batch 1, six cameras, CE on the logits), alternated over
``--rounds`` so that a machine whose speed drifts moves both alike.

    python benchmarks/channels_last.py --config study_hr [--precision 32,bf16-mixed] [--rounds 3] [--json out.json]

Rows per precision: the whole step (forward, CE, backward) and its image part alone (backbone + neck forward and
backward, a mean of the features as the loss), each the median over ``--repeats`` after a warm-up, then the median
over the rounds. The ratio printed is channels-last / NCHW (below 1: channels-last is faster).
"""
from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="study_hr")
    ap.add_argument("--precision", default="32", help="comma-separated: 32, bf16-mixed")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    from radocc.commands.profile import _inputs
    from radocc.engine.module import check_precision
    from radocc.models import build_student

    cfg, inp = _inputs(args.config, args.threads)
    precisions = args.precision.split(",")
    for p in precisions:
        check_precision(p)
    torch.manual_seed(0)
    target = torch.randint(0, cfg.student.num_classes, (1, *cfg.grid.build().shape))
    models = {}
    for mode in ("nchw", "channels_last"):
        s = dataclasses.replace(cfg.student, channels_last=mode == "channels_last")
        models[mode] = build_student(dataclasses.replace(cfg, student=s)).train()
    models["channels_last"].load_state_dict(models["nchw"].state_dict())

    def step(m, precision):
        with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16-mixed"):
            logits = m(**inp)["logits"]
        F.cross_entropy(logits.float(), target).backward()
        m.zero_grad(set_to_none=True)

    def image_part(m, precision):
        with torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16-mixed"):
            f = m.features(inp["images"])
        f.float().mean().backward()
        m.zero_grad(set_to_none=True)

    def timed(fn, *a):
        fn(*a)
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn(*a)
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    rows = {(p, part, mode): [] for p in precisions for part in ("step", "image") for mode in models}
    for r in range(args.rounds):
        for p in precisions:
            for part, fn in (("step", step), ("image", image_part)):
                for mode, m in models.items():
                    rows[(p, part, mode)].append(timed(fn, m, p))
        print(f"round {r + 1}: " + ", ".join(f"{p} {part} {mode} {ts[-1]:.3f} s" for (p, part, mode), ts in rows.items()),
              flush=True)
    med = {k: statistics.median(v) for k, v in rows.items()}
    print(f"\n{args.config}, {args.threads} threads, median of {args.rounds} rounds x {args.repeats} repeats:\n")
    print("| precision | part | NCHW s | channels-last s | ratio |")
    print("| --- | --- | ---: | ---: | ---: |")
    doc = {"config": args.config, "threads": args.threads, "rounds": args.rounds, "repeats": args.repeats, "rows": []}
    for p in precisions:
        for part, label in (("step", "student training step"), ("image", "backbone + neck fwd + bwd")):
            a, b = med[(p, part, "nchw")], med[(p, part, "channels_last")]
            print(f"| {p} | {label} | {a:.3f} | {b:.3f} | {b / a:.2f} |")
            doc["rows"].append({"precision": p, "part": part, "nchw_s": a, "channels_last_s": b, "ratio": b / a,
                                "rounds_nchw": rows[(p, part, "nchw")], "rounds_channels_last": rows[(p, part, "channels_last")]})
    report(doc, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
