"""Cost of one RenderedDistillation call against one student training step (demo-like config).

One call = sample rays, render teacher (no_grad) and student on the same samples, RDC + SAD + KL,
then backward to the student's logits. The student step = forward + backward + AdamW of the project's `tiny`
student (configs/tiny.toml: ResNet-18, 6 x 64 x 176 images, LSS into a 100 x 100 x 8 grid, SSC
decoder) on one sample, cross-entropy. ``--stand-in`` times the earlier stand-in model instead.
Same process; the ratio is distill / step.

``--recipe authors_r50`` (with ``--index`` of a synthetic world, e.g. ``outputs/demo/world/index.json``)
adds the authors' recipe on one real training sample: rays at every pixel with a LiDAR return (their
count is printed), the fixed sampler, softplus density, the authors' RDC and the semantic KL; and the
full distillation training step (the frozen teacher's forward, the student's step and the
distillation call) against the student's step, the ratio the paper reports as 1.52x (supp. Table 1).

``--precision bf16-mixed`` also times the recipe's student step and full distillation step with the
student's and the teacher's forward passes under bfloat16 autocast (``[train] precision``; the losses and
the rendering stay float32), beside the float32 ones in the same run.

    python benchmarks/distill.py [--rays 4096 16384 67584] [--recipe authors_r50 --index I] [--precision bf16-mixed]
                                 [--json out.json]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import report  # noqa: E402

from radocc.data.cameras import nuscenes_rig  # noqa: E402
from radocc.distill import RenderedDistillation  # noqa: E402
from radocc.ops import VoxelGrid, generate_rays  # noqa: E402

GRID = VoxelGrid((-20.0, -20.0, -1.0), (20.0, 20.0, 2.2), (0.4, 0.4, 0.4))  # 100 x 100 x 8
H, W = 64, 176


class StandInStudent(nn.Module):
    """ResNet-18 trunk + LSS lift + 3 Conv3d + head; indices of the lift precomputed once."""

    def __init__(self, K, cam2ego, channels=32, depth_bins=torch.arange(1.0, 45.0, 0.5)):
        super().__init__()
        r = torchvision.models.resnet18(weights=None)
        self.trunk = nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool, r.layer1, r.layer2, r.layer3)  # stride 16
        self.depth_bins = depth_bins
        self.head2d = nn.Conv2d(256, len(depth_bins) + channels, 1)
        self.c = channels
        fh, fw = H // 16, W // 16
        # rays through feature-pixel centres, points at every depth bin, voxel index of each
        scale = torch.diag(torch.tensor([fw / W, fh / H, 1.0]))
        o, d = generate_rays((scale @ K)[None], cam2ego[None], fh, fw)
        pts = o[0, ..., None, :] + d[0, ..., None, :] * depth_bins[:, None]  # (N, fh, fw, D, 3)
        idx, inside = GRID.voxel_index(pts.reshape(-1, 3))
        self.register_buffer("flat", GRID.flat_index(idx))
        self.register_buffer("inside", inside)
        self.convs = nn.Sequential(*[nn.Sequential(nn.Conv3d(channels, channels, 3, padding=1), nn.BatchNorm3d(channels),
                                                   nn.ReLU()) for _ in range(3)])
        self.cls = nn.Conv3d(channels, 18, 1)

    def forward(self, images):
        n = images.shape[0]
        f = self.head2d(self.trunk(images))  # (N, D + C, fh, fw)
        depth = f[:, : len(self.depth_bins)].softmax(1)
        ctx = f[:, len(self.depth_bins):]
        lifted = (depth[:, None] * ctx[:, :, None]).permute(1, 0, 3, 4, 2).reshape(self.c, -1)  # (C, N*fh*fw*D)
        vol = lifted.new_zeros(self.c, GRID.num_voxels).index_add_(1, self.flat[self.inside], lifted[:, self.inside])
        vol = vol.view(1, self.c, *GRID.shape)
        return self.cls(self.convs(vol))


def timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rays", type=int, nargs="+", default=[4096, 16384, 6 * H * W])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    ap.add_argument("--stand-in", action="store_true", help="time the stand-in student, not configs/tiny.toml")
    ap.add_argument("--recipe", default=None, help="also time this recipe (configs/recipes/) on a real sample")
    ap.add_argument("--index", default=None, help="index of the world the --recipe sample comes from")
    ap.add_argument("--precision", default="32", choices=["32", "bf16-mixed"],
                    help="also time the --recipe steps at this precision, beside float32")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    K, T = nuscenes_rig(H, W)
    if args.stand_in:
        student = StandInStudent(K, T)
        images = torch.randn(6, 3, H, W)
        run_student = student
        name = "stand-in (ResNet-18 trunk + LSS lift + 3 Conv3d)"
    else:
        from radocc.models import CameraStudent, load_config

        student = CameraStudent(load_config(str(Path(__file__).resolve().parents[1] / "configs" / "tiny.toml")))
        images = torch.randn(1, 6, 3, H, W)
        geo = (K[None], T[None], torch.eye(3).expand(1, 6, 3, 3).clone(), torch.eye(4)[None])

        def run_student(x):
            return student(x, *geo)["logits"]

        name = "radocc tiny student (configs/tiny.toml)"
    opt = torch.optim.AdamW(student.parameters(), lr=1e-4)
    target = torch.randint(0, 18, (1, *GRID.shape))
    teacher_logits = torch.randn(1, 18, *GRID.shape) * 2
    seg = (torch.arange(H)[:, None] // 8 * 32 + torch.arange(W)[None] // 8).expand(1, 6, H, W).contiguous()

    def student_step():
        opt.zero_grad()
        F.cross_entropy(run_student(images), target).backward()
        opt.step()

    with torch.no_grad():
        student_logits = run_student(images)  # the call is timed on these, with no student forward in it

    def distill_call(rd):
        logits = student_logits.detach().requires_grad_()
        losses = rd(teacher_logits, logits, K[None], T[None], (H, W), segments=seg)
        sum(losses.values()).backward()

    student_step()
    t_step = timed(student_step, args.repeats)
    print(f"demo-like config: grid {GRID.shape}, 6 x {H} x {W} images, {torch.get_num_threads()} threads")
    print(f"{name} training step (fwd+bwd+AdamW): {t_step:.3f} s")
    rows = []
    print(f"  {'rays':>7s} {'distill s':>10s} {'ratio to step':>14s}")
    for n in args.rays:
        rd = RenderedDistillation(GRID, num_rays=n)
        distill_call(rd)
        t_total = timed(lambda: distill_call(rd), args.repeats)
        rows.append({"rays": n, "distill_seconds": t_total, "ratio_to_student_step": t_total / t_step})
        print(f"  {n:7d} {t_total:10.3f} {t_total / t_step:13.1%}")
    doc = {"benchmark": "distill", "grid": GRID.shape, "image": [H, W], "student_step_seconds": t_step,
           "student": name, "results": rows}
    if args.recipe:
        if args.stand_in or not args.index:
            raise SystemExit("--recipe needs the tiny student (no --stand-in) and --index")
        doc["recipe"] = recipe_rows(args, student, opt)
    report(doc, args.json)


def recipe_rows(args, student, opt) -> dict:
    """The recipe's distillation call and full distillation step on the first training sample."""
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import camera_inputs, lidar_pixel_maps, rendered_distillation, rendered_losses
    from radocc.engine.run import data_config
    from radocc.models import FusionTeacher, load_config
    from radocc.models.config import apply_recipe
    from radocc.ops import authors_num_samples, authors_step, ray_depth_scale, sample_fixed

    cfg = apply_recipe(load_config(str(Path(__file__).resolve().parents[1] / "configs" / "tiny.toml")), args.recipe)
    batch = collate([OccDataset(args.index, "train", data_config(cfg, "distill", segments=cfg.train.lambda_sad > 0),
                                train=True, seed=0)[(0, 0)]])
    rays = int((lidar_pixel_maps(batch, (cfg.student.depth_min, cfg.student.depth_max), cfg.train.render_scale)[0] > 0).sum())
    rd = rendered_distillation(cfg)
    rd.keep_renders = True
    teacher = FusionTeacher(cfg).eval()
    target = batch["semantics"]

    with torch.no_grad():
        t_logits = teacher(batch["points"], **camera_inputs(batch))["logits"]
        s_logits = student(**camera_inputs(batch))["logits"]

    def distill_only():  # the call alone: rendering, losses and their backward to the student's logits
        logits = s_logits.detach().requires_grad_()
        sum(rendered_losses(rd, cfg, batch, t_logits, logits, torch.Generator().manual_seed(0)).values()).backward()

    student_only, full_step, teacher_forward = training_steps(batch, student, opt, teacher, rd, cfg, target, "32")
    student_only()
    full_step()
    t_student = timed(student_only, args.repeats)
    t_call = timed(distill_only, args.repeats)
    t_full = timed(full_step, args.repeats)
    t_teacher = timed(teacher_forward, args.repeats)
    # the reference path beside it: every one of the N samples of every ray rendered
    rd.fixed_drop_outside = False
    t_call_all = timed(distill_only, args.repeats) if rd.sampler == "fixed" else t_call
    rd.fixed_drop_outside = True
    distill_only()
    n_bins = authors_num_samples(rd.grid, rd.fixed_stepsize) if rd.sampler == "fixed" else None
    kept = rd.last.student.samples.num_samples
    t_samp = t_samp_all = None
    if n_bins:  # the sampler alone on these rays: each ray's window of k, against all N generated and then filtered
        step, zs = authors_step(rd.grid, rd.fixed_stepsize), ray_depth_scale(rd.last.rays, batch["cam2ego"], batch.get("bda"))

        def all_then_filter():
            s = sample_fixed(rd.last.rays, rd.grid, step, n_bins, zs)
            return s.select(s.coef.abs().sum(1) > 0)

        assert torch.equal(all_then_filter().index, sample_fixed(rd.last.rays, rd.grid, step, n_bins, zs, False).index)
        t_samp = timed(lambda: sample_fixed(rd.last.rays, rd.grid, step, n_bins, zs, keep_outside=False), args.repeats)
        t_samp_all = timed(all_then_filter, args.repeats)
    row = {"recipe": args.recipe, "lidar_rays": rays, "samples_per_ray": n_bins, "samples_rendered": kept,
           "distill_call_all_samples_seconds": t_call_all, "drop_outside_speedup": t_call_all / t_call,
           "student_step_seconds": t_student, "distill_call_seconds": t_call,
           "teacher_forward_seconds": t_teacher, "full_step_seconds": t_full,
           "call_ratio_to_student_step": t_call / t_student, "full_step_ratio": t_full / t_student,
           "sampler_window_seconds": t_samp, "sampler_all_then_filter_seconds": t_samp_all}
    print(f"\n{args.recipe} on a real sample: {rays} LiDAR-pixel rays; student step {t_student:.3f} s, "
          f"distillation call {t_call:.3f} s ({t_call / t_student:.1%}), teacher forward {t_teacher:.3f} s, "
          f"full distillation step {t_full:.3f} s = {t_full / t_student:.2f}x the student step")
    if args.precision == "bf16-mixed":
        row["bf16_mixed"] = bf16_rows(batch, student, opt, teacher, rd, cfg, target, args.repeats, t_student)
    if n_bins:
        print(f"fixed sampler: {n_bins} samples a ray, {kept / (rays * n_bins):.1%} of them inside the box and rendered; "
              f"rendering all of them (the reference path) the call takes {t_call_all:.3f} s, "
              f"{t_call_all / t_call:.2f}x the call without the outside ones")
        print(f"the fixed sampler alone: {t_samp:.3f} s generating each ray's window of k around the box, "
              f"{t_samp_all:.3f} s generating all N and filtering ({t_samp_all / t_samp:.2f}x)")
    return row


def training_steps(batch, student, opt, teacher, rd, cfg, target, precision: str):
    """(student step, full distillation step, teacher forward) as ``[train] precision`` trains them: the forward
    passes under bfloat16 autocast for ``"bf16-mixed"``, the losses and the rendering in float32 either way."""
    from radocc.engine.module import camera_inputs, rendered_losses

    def ac():
        return torch.autocast("cpu", torch.bfloat16, enabled=precision == "bf16-mixed")

    def student_only():
        opt.zero_grad()
        with ac():
            logits = student(**camera_inputs(batch))["logits"]
        F.cross_entropy(logits.float(), target).backward()
        opt.step()

    def full_step():
        opt.zero_grad()
        with torch.no_grad(), ac():
            tl = teacher(batch["points"], **camera_inputs(batch))["logits"].float()
        with ac():
            logits = student(**camera_inputs(batch))["logits"].float()
        losses = rendered_losses(rd, cfg, batch, tl, logits, torch.Generator().manual_seed(0))
        (F.cross_entropy(logits, target) + sum(losses.values())).backward()
        opt.step()

    def teacher_forward():
        with torch.no_grad(), ac():
            teacher(batch["points"], **camera_inputs(batch))

    return student_only, full_step, teacher_forward


def bf16_rows(batch, student, opt, teacher, rd, cfg, target, repeats, t_student32) -> dict:
    """The student step, the teacher's forward and the full distillation step at ``"bf16-mixed"``."""
    student_only, full_step, teacher_fwd = training_steps(batch, student, opt, teacher, rd, cfg, target, "bf16-mixed")
    student_only()
    full_step()
    t_student, t_full, t_teacher = timed(student_only, repeats), timed(full_step, repeats), timed(teacher_fwd, repeats)
    print(f"bf16-mixed: student step {t_student:.3f} s ({t_student / t_student32:.2f}x the float32 one), teacher forward "
          f"{t_teacher:.3f} s, full distillation step {t_full:.3f} s = {t_full / t_student:.2f}x the bf16 student step, "
          f"{t_full / t_student32:.2f}x the float32 student step")
    return {"student_step_seconds": t_student, "teacher_forward_seconds": t_teacher, "full_step_seconds": t_full,
            "full_step_ratio": t_full / t_student, "full_step_ratio_to_float32_student": t_full / t_student32,
            "student_step_speedup": t_student32 / t_student}


if __name__ == "__main__":
    main()
