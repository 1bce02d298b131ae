"""Is the teacher's knowledge reaching the student? Rendered-ray statistics of several checkpoints.

Every model is rendered on the same camera rays (drawn once per sample, seeded) and on the same
voxel-traversal samples as the ground truth (hard density from the labels). Per model:

- ``depth_err``: mean |rendered depth - GT depth| (m) over rays whose GT ray hits something in the box;
- ``class_acc``: share of those rays whose rendered class (argmax of rendered semantics) is the GT
  class of the first occupied voxel;
- ``entropy``: mean entropy (nats) of the ray termination distribution (w_1..w_N, T_{N+1}) - how sharp it is;
- ``kl_to_teacher``: mean KL(teacher || model) of those distributions - the raw RDC loss;
- ``escaped``: mean T_{N+1}.
"""
from __future__ import annotations

import torch


def _entropy(weights, escaped, ray_indices, num_rays):
    w = weights.double().clamp(min=1e-12)
    h = torch.zeros(num_rays, dtype=torch.float64).index_add_(0, ray_indices, -w * w.log())
    e = escaped.double().clamp(min=1e-12)
    return h - e * e.log()


def diagnose(ckpts: dict[str, str], index: str, split: str = "val", teacher: str = "teacher", num_rays: int = 4096,
             max_samples: int = 8, seed: int = 0) -> dict[str, dict[str, float]]:
    """Statistics (see the module docstring) of each checkpoint in ``ckpts``; ``teacher`` names the
    reference of ``kl_to_teacher``."""
    from radocc.data.dataset import OccDataset, collate
    from radocc.distill.rdc import rdc_loss
    from radocc.engine.module import predict_logits
    from radocc.engine.run import build_model, data_config, load_checkpoint
    from radocc.ops import density_from_labels, density_from_logits, make_samples, render_samples, semantics_from_logits
    from radocc.ops.rays import rays_from_pixels, sample_pixels

    if teacher not in ckpts:
        raise ValueError(f"the reference {teacher!r} is not among the checkpoints {sorted(ckpts)}")
    models = {}
    for name, path in ckpts.items():
        cfg, stage, state = load_checkpoint(path)
        models[name] = (build_model(cfg, stage, state, where=str(path)), stage, cfg)
    cfg = models[teacher][2]
    grid = cfg.grid.build()
    ds = OccDataset(index, split, data_config(cfg, "teacher", segments=False), train=False)
    sums: dict[str, dict[str, float]] = {n: {"depth_err": 0.0, "class_acc": 0.0, "entropy": 0.0, "kl_to_teacher": 0.0,
                                             "escaped": 0.0} for n in ckpts}
    hit_total, ray_total = 0, 0
    g = torch.Generator().manual_seed(seed)
    picks = torch.linspace(0, len(ds) - 1, min(max_samples, len(ds))).round().long().tolist()
    for i in picks:
        batch = collate([ds[i]])
        h, w = batch["images"].shape[-2:]
        bi, vi, pix = sample_pixels(num_rays, 1, batch["K"].shape[1], h, w, generator=g)
        rays = rays_from_pixels(bi, vi, pix, batch["K"], batch["cam2ego"], batch["img_aug"], batch["bda"])
        samples = make_samples(rays, grid, "voxel", 0.2)
        gt = render_samples(density_from_labels(batch["semantics"]), None, samples)
        hit = gt.escaped < 0.5
        # GT class of the first occupied voxel along each hitting ray
        occ = batch["semantics"].reshape(-1)[samples.index] != 17
        first = torch.full((len(rays),), samples.num_samples, dtype=torch.long)
        pos = torch.arange(samples.num_samples)
        first.scatter_reduce_(0, samples.ray_indices[occ], pos[occ], reduce="amin")
        gt_cls = torch.where(first < samples.num_samples,
                             batch["semantics"].reshape(-1)[samples.index[first.clamp(max=samples.num_samples - 1)]], 17)
        renders = {}
        for name, (model, stage, mcfg) in models.items():
            logits = predict_logits(model, stage, batch)
            renders[name] = render_samples(density_from_logits(logits, voxel_size=grid.voxel_size[0]),
                                           semantics_from_logits(logits), samples)
        ref = renders[teacher]
        for name, r in renders.items():
            s = sums[name]
            s["depth_err"] += float((r.depth[hit] - gt.depth[hit]).abs().sum())
            s["class_acc"] += float((r.semantics[hit].argmax(-1) == gt_cls[hit]).sum())
            s["entropy"] += float(_entropy(r.weights, r.escaped, samples.ray_indices, len(rays)).sum())
            s["kl_to_teacher"] += float(rdc_loss(ref.weights, ref.escaped, r.weights, r.escaped, samples.ray_indices,
                                                 len(rays))) * len(rays)
            s["escaped"] += float(r.escaped.sum())
        hit_total += int(hit.sum())
        ray_total += len(rays)
    out = {}
    for name, s in sums.items():
        out[name] = {"depth_err": s["depth_err"] / max(1, hit_total), "class_acc": 100 * s["class_acc"] / max(1, hit_total),
                     "entropy": s["entropy"] / ray_total, "kl_to_teacher": s["kl_to_teacher"] / ray_total,
                     "escaped": s["escaped"] / ray_total}
    out["_rays"] = {"rays": ray_total, "gt_hit_rays": hit_total, "samples": len(picks)}
    return out


def diagnose_table(res: dict) -> str:
    meta = res["_rays"]
    lines = [f"Rendered camera rays, {meta['rays']} rays over {meta['samples']} samples ({meta['gt_hit_rays']} hit the GT "
             "inside the box)\n", "| model | depth error (m) | rendered class acc. (%) | entropy (nats) | KL(teacher‖model) | "
             "escaped |", "| --- | --- | --- | --- | --- | --- |"]
    for name, r in res.items():
        if name.startswith("_"):
            continue
        lines.append(f"| {name} | {r['depth_err']:.2f} | {r['class_acc']:.1f} | {r['entropy']:.2f} | {r['kl_to_teacher']:.3f} | "
                     f"{r['escaped']:.3f} |")
    return "\n".join(lines) + "\n"
