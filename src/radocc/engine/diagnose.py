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


def loss_balance(student: str, teacher: str, index: str, train_overrides: dict | None = None, max_samples: int = 4,
                 seed: int = 0) -> dict[str, dict[str, float]]:
    """Are the loss scales sane? Each loss term's gradient at the student's logits, against the
    occupancy CE's, on augmented training batches of ``index``.

    The student checkpoint gives the model and (with ``train_overrides`` applied, e.g.
    ``{"kl_reduction": "bin", "lambda_rdc": 1.0}``) the distillation settings; every term is taken
    with its weight. Per term: ``loss`` (weighted value), ``grad_ratio`` = |dL/dz| / |dL_occ/dz| over
    the whole logit volume z, and ``cos_classes`` = cosine between its gradient and the CE's on the
    non-free class logits (how much it pushes the classes the way the labels do). Averaged over the
    samples. The ratio, not the loss value, says which term drives training: gradient clipping
    scales all terms together, so a term with ratio 100 leaves the CE ~1% of every update.
    """
    import dataclasses

    import torch.nn.functional as F

    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import camera_inputs, occupancy_loss, predict_logits, rendered_distillation, select_mask
    from radocc.engine.run import build_model, data_config, load_checkpoint

    scfg, sstage, sstate = load_checkpoint(student)
    tcfg, tstage, tstate = load_checkpoint(teacher)
    if tstage != "teacher":
        raise ValueError(f"{teacher}: is a {tstage!r} checkpoint, not a teacher")
    t = dataclasses.replace(scfg.train, **(train_overrides or {}))
    smodel = build_model(scfg, sstage, sstate, where=str(student)).eval()
    tmodel = build_model(tcfg, "teacher", tstate, where=str(teacher)).eval()
    grid = scfg.grid.build()
    rd = rendered_distillation(grid, t)
    ds = OccDataset(index, "train", data_config(scfg, "distill", segments=t.lambda_sad > 0), train=True, seed=seed)
    picks = torch.linspace(0, len(ds) - 1, min(max_samples, len(ds))).round().long().tolist()
    sums: dict[str, dict[str, float]] = {}
    for j, i in enumerate(picks):
        batch = collate([ds[(1, i)]])
        with torch.no_grad():
            tz = predict_logits(tmodel, "teacher", batch)
            z0 = smodel(**camera_inputs(batch))["logits"]
        z = z0.detach().requires_grad_()
        terms = {"loss_occ": occupancy_loss(z, batch["semantics"], select_mask(batch, t.loss_mask), None)}
        terms.update(rd(tz, z, batch["K"], batch["cam2ego"], tuple(batch["images"].shape[-2:]), batch["img_aug"],
                        batch["bda"], segments=batch.get("segments"),
                        generator=torch.Generator().manual_seed(seed * 1_000_003 + j)))
        grads = {k: torch.autograd.grad(v, z, retain_graph=True)[0] for k, v in terms.items()}
        g_ce = grads["loss_occ"]
        for k, g in grads.items():
            s = sums.setdefault(k, {"loss": 0.0, "grad_ratio": 0.0, "cos_classes": 0.0})
            s["loss"] += float(terms[k].detach())
            s["grad_ratio"] += float(g.norm() / g_ce.norm().clamp(min=1e-30))
            s["cos_classes"] += float(F.cosine_similarity(g[:, :-1].flatten().double(), g_ce[:, :-1].flatten().double(), dim=0))
    return {k: {m: v / len(picks) for m, v in s.items()} for k, s in sums.items()}


def balance_table(res: dict, title: str = "") -> str:
    lines = [title + "\n" if title else "", "| term | weighted loss | gradient at the logits / CE's | cosine with CE (class logits) |",
             "| --- | --- | --- | --- |"]
    for k, r in res.items():
        lines.append(f"| {k} | {r['loss']:.3f} | {r['grad_ratio']:.2f} | {r['cos_classes']:.3f} |")
    return "\n".join(line for line in lines if line) + "\n"
