"""The student's training step with the cuts made to it, each against the step without them, side by side in one
process: the same weights, the same random inputs of the preset's size (``radocc profile``'s: batch 1, six cameras,
CE on the logits), alternated over ``--rounds`` so that a machine whose speed drifts moves every row alike.

    python benchmarks/student_step.py --config study_hr [--precision 32,bf16-mixed] [--rounds 10] [--json out.json]

The steps:
  formed          the LSS lift forms the (N, D, h, w, C) depth x context product and pools it
                  (``voxel_pool``, the reference path): the baseline of the ratios
  pooled          the lift pools the product without forming it (``voxel_pool_outer``, the training path)
  pooled_nhwc     and the backbone + neck in the channels-last memory format ([student] channels_last)
Each is timed whole (forward, CE, backward) and in its image part alone (backbone + neck forward and backward, a
mean of the features as the loss): one warm-up each, then every row in turn for ``--repeats`` steps (their median),
round after round; the median over the rounds. This machine's speed moves by a fifth within seconds: many short
rounds, not a few long ones.
The ratio printed is the row's time over the formed step's at the same precision (below 1: faster).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

STEPS = ("formed", "pooled", "pooled_nhwc")


def _formed_pool(depth, context, index, inside, batch_size, grid):
    """The reference: voxel_pool of the formed (B, N, D, h, w, C) product."""
    from radocc.ops.voxel_pool import voxel_pool

    return voxel_pool((depth[:, :, :, None] * context[:, :, None]).permute(0, 1, 2, 4, 5, 3), index, inside,
                      batch_size, grid)


@contextlib.contextmanager
def _pool_path(formed: bool):
    import radocc.models.student as student

    fast = student.voxel_pool_outer
    student.voxel_pool_outer = _formed_pool if formed else fast
    try:
        yield
    finally:
        student.voxel_pool_outer = fast


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="study_hr")
    ap.add_argument("--precision", default="32", help="comma-separated: 32, bf16-mixed")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    from radocc._runtime import keep_freed_memory
    from radocc.commands.profile import _inputs
    from radocc.engine.module import check_precision
    from radocc.models import build_student

    keep_freed_memory()  # as radocc train and radocc profile run: freed heap reused, not faulted in anew

    cfg, inp = _inputs(args.config, args.threads)
    precisions = args.precision.split(",")
    for p in precisions:
        check_precision(p)
    torch.manual_seed(0)
    target = torch.randint(0, cfg.student.num_classes, (1, *cfg.grid.build().shape))
    nchw = build_student(cfg).train()
    nhwc = build_student(dataclasses.replace(cfg, student=dataclasses.replace(cfg.student, channels_last=True))).train()
    nhwc.load_state_dict(nchw.state_dict())
    models = {"formed": nchw, "pooled": nchw, "pooled_nhwc": nhwc}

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
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn(*a)
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    parts = {"step": step, "image": image_part}
    rows = {(p, part, name): [] for p in precisions for part in parts for name in STEPS
            if not (part == "image" and name == "pooled")}  # the pooling is not in the image part
    for p, part, name in rows:  # one warm-up each, then the rows in turn, round after round
        with _pool_path(formed=name == "formed"):
            parts[part](models[name], p)
    for r in range(args.rounds):
        for p, part, name in rows:
            with _pool_path(formed=name == "formed"):
                rows[(p, part, name)].append(timed(parts[part], models[name], p))
        print(f"round {r + 1}: " + ", ".join(f"{p} {part} {name} {ts[-1]:.3f} s" for (p, part, name), ts in rows.items()),
              flush=True)
    med = {k: statistics.median(v) for k, v in rows.items()}
    print(f"\n{args.config}, {args.threads} threads, median of {args.rounds} rounds x {args.repeats} repeats:\n")
    print("| precision | part | step | seconds | ratio to formed |")
    print("| --- | --- | --- | ---: | ---: |")
    doc = {"config": args.config, "threads": args.threads, "rounds": args.rounds, "repeats": args.repeats, "rows": []}
    for (p, part, name), s in med.items():
        base = med[(p, part, "formed")]
        label = "student training step" if part == "step" else "backbone + neck fwd + bwd"
        print(f"| {p} | {label} | {name} | {s:.3f} | {s / base:.2f} |")
        doc["rows"].append({"precision": p, "part": part, "step": name, "seconds": s, "ratio": s / base,
                            "rounds": rows[(p, part, name)]})
    report(doc, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
