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
from torch import Tensor


def spread(n: int, k: int) -> list[int]:
    """At most ``k`` indices spread evenly over ``range(n)``, first and last included."""
    return torch.linspace(0, n - 1, min(k, n)).round().long().tolist()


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
    picks = spread(len(ds), max_samples)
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


def class_push(grad: Tensor, logits: Tensor, semantics: Tensor, mask: Tensor, class_ids: list[int]) -> Tensor:
    """(2, K) float64 sums over each class's voxels inside ``mask``: the voxel count, and the
    first-order gain in log p(label) there per unit step of gradient descent along ``grad``:
    ``-<grad_v, e_y - softmax(z_v)>`` summed over the class's voxels v (``d log p_y / dz = e_y - p``).

    Positive: a step against ``grad`` raises the labelled class's probability on those voxels;
    negative: it lowers it (the term suppresses that class). For ``grad`` = the gradient of
    ``-sum log p_y`` itself, each voxel gives ``|e_y - p|^2``.

    Args:
        grad, logits: (C+1, X, Y, Z); semantics: (X, Y, Z) int labels; mask: (X, Y, Z) bool.
    """
    p = logits.double().softmax(0)
    g = grad.double()
    out = torch.zeros(2, len(class_ids), dtype=torch.float64)
    for j, c in enumerate(class_ids):
        sel = (semantics == c) & mask.bool()
        out[0, j] = sel.sum()
        if bool(sel.any()):
            gv, pv = g[:, sel], p[:, sel]  # (C+1, V)
            out[1, j] = -(gv[c] - (gv * pv).sum(0)).sum()  # <g, e_c - p> = g_c - <g, p>
    return out


def loss_balance(student: str, teacher: str, index: str, train_overrides: dict | None = None, max_samples: int = 4,
                 seed: int = 0, classes=(), through: str = "logits") -> dict[str, dict[str, float]]:
    """Are the loss scales sane? Each loss term's gradient at the student's logits, against the
    occupancy CE's, on augmented training batches of ``index``.

    The student checkpoint gives the model and (with ``train_overrides`` applied, e.g.
    ``{"kl_reduction": "bin", "lambda_rdc": 1.0}``) the distillation settings; every term is taken
    with its weight, the occupancy-logit KD (``lambda_prob_kd``) included. Per term: ``loss``
    (weighted value), ``grad_ratio`` = |dL/dz| / |dL_occ/dz| over the whole logit volume z, and
    ``cos_classes`` = cosine between its gradient and the CE's on the non-free class logits (how
    much it pushes the classes the way the labels do). Averaged over the samples. The ratio, not the
    loss value, says which term drives training: gradient clipping scales all terms together, so a
    term with ratio 100 leaves the CE ~1% of every update.

    With ``classes`` (Occ3D names), also ``push_<class>``: the term's gain in log p(label) on that
    class's voxels in the loss mask per unit descent step (:func:`class_push`), as a share of the
    occupancy CE's gain there (summed over the samples first); negative = the term suppresses the
    class.

    ``through="params"`` takes every gradient at the student's parameters instead of its logits
    (the model still in eval mode): ``grad_ratio`` and ``cos_classes`` are then over all parameters,
    and ``push_<class>`` is ``-<dL/dtheta, d sum log p_y / dtheta>`` over the class's voxels, the
    first-order change one SGD step on the term makes there through the network's shared weights
    (so it sees what a term's gradient on other voxels does to these).
    """
    import dataclasses

    import torch.nn.functional as F

    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import (occupancy_loss, predict_logits, prob_kd_term, rendered_distillation, student_inputs,
                                      rendered_losses, select_mask)
    from radocc.engine.run import build_model, data_config, load_checkpoint

    if through not in ("logits", "params"):
        raise ValueError(f"through must be 'logits' or 'params', got {through!r}")
    scfg, sstage, sstate = load_checkpoint(student)
    tcfg, tstage, tstate = load_checkpoint(teacher)
    if tstage != "teacher":
        raise ValueError(f"{teacher}: is a {tstage!r} checkpoint, not a teacher")
    t = dataclasses.replace(scfg.train, **(train_overrides or {}))
    smodel = build_model(scfg, sstage, sstate, where=str(student)).eval()
    tmodel = build_model(tcfg, "teacher", tstate, where=str(teacher)).eval()
    dcfg = dataclasses.replace(scfg, train=t)
    rd = rendered_distillation(dcfg)
    ds = OccDataset(index, "train", data_config(scfg, "distill", segments=t.lambda_sad > 0), train=True, seed=seed)
    picks = spread(len(ds), max_samples)
    ids = _class_index(classes) if classes else []
    sums: dict[str, dict[str, float]] = {}
    pushes: dict[str, Tensor] = {}
    for j, i in enumerate(picks):
        batch = collate([ds[(1, i)]])
        with torch.no_grad():
            tz = predict_logits(tmodel, "teacher", batch)
        if through == "params":
            params = [q for q in smodel.parameters() if q.requires_grad]
            z = smodel(**student_inputs(smodel, batch))["logits"]
            z0 = z.detach()
        else:
            with torch.no_grad():
                z0 = smodel(**student_inputs(smodel, batch))["logits"]
            z = z0.detach().requires_grad_()
            params = [z]

        def grad_of(value: Tensor) -> Tensor:
            gs = torch.autograd.grad(value, params, retain_graph=True, allow_unused=True)
            return torch.cat([(torch.zeros_like(q) if g is None else g).flatten().double() for q, g in zip(params, gs)])

        terms = {"loss_occ": occupancy_loss(z, batch["semantics"], select_mask(batch, t.loss_mask), None)}
        terms.update(rendered_losses(rd, dcfg, batch, tz, z, torch.Generator().manual_seed(seed * 1_000_003 + j)))
        if t.lambda_prob_kd > 0:  # the occupancy-logit KD, as the training step takes it (the Swin-B recipe's third term)
            terms["loss_prob_kd"] = prob_kd_term(t, tz, z)
        grads = {k: grad_of(v) for k, v in terms.items()}
        g_ce = grads["loss_occ"]
        if ids:
            mask = select_mask(batch, t.loss_mask)
            mask = torch.ones_like(batch["semantics"], dtype=torch.bool) if mask is None else mask
            if through == "params":
                logp = z[0].log_softmax(0)
                objs = []
                for c in ids:
                    sel = (batch["semantics"][0] == c) & mask[0].bool()
                    objs.append(grad_of(logp[c][sel].sum()) if bool(sel.any()) else None)
                for k, g in grads.items():
                    gain = torch.tensor([0.0 if o is None else float(-(g @ o)) for o in objs], dtype=torch.float64)
                    pushes[k] = pushes.get(k, 0) + gain
            else:
                for k, g in grads.items():
                    pushes[k] = pushes.get(k, 0) + class_push(g.view_as(z0)[0], z0[0], batch["semantics"][0], mask[0], ids)[1]
        for k, g in grads.items():
            s = sums.setdefault(k, {"loss": 0.0, "grad_ratio": 0.0, "cos_classes": 0.0})
            s["loss"] += float(terms[k].detach())
            s["grad_ratio"] += float(g.norm() / g_ce.norm().clamp(min=1e-30))
            if through == "params":
                s["cos_classes"] += float(F.cosine_similarity(g, g_ce, dim=0))
            else:
                gz, gcz = g.view_as(z0), g_ce.view_as(z0)
                s["cos_classes"] += float(F.cosine_similarity(gz[:, :-1].flatten(), gcz[:, :-1].flatten(), dim=0))
    res = {k: {m: v / len(picks) for m, v in s.items()} for k, s in sums.items()}
    for k, push in pushes.items():
        ce = pushes["loss_occ"]
        for j, cls in enumerate(classes):
            res[k][f"push_{cls}"] = float(push[j] / ce[j]) if float(ce[j]) != 0 else float("nan")
    return res


def balance_table(res: dict, title: str = "") -> str:
    extra = [m for m in next(iter(res.values()), {}) if m.startswith("push_")]
    lines = [title + "\n" if title else "", "| term | weighted loss | gradient norm / CE's | cosine with CE's gradient (at the logits: class logits only) |"
             + "".join(f" push on {m[5:]} / CE's |" for m in extra), "| --- | --- | --- | --- |" + " --- |" * len(extra)]
    for k, r in res.items():
        lines.append(f"| {k} | {r['loss']:.3f} | {r['grad_ratio']:.2f} | {r['cos_classes']:.3f} |"
                     + "".join(f" {r[m]:+.3f} |" for m in extra))
    return "\n".join(line for line in lines if line) + "\n"


REACH_CLASSES = ("car", "manmade", "vegetation")


def _class_index(names) -> list[int]:
    from radocc.classes import OCC3D_CLASSES

    bad = [n for n in names if n not in OCC3D_CLASSES]
    if bad:
        raise ValueError(f"unknown class(es) {bad}; known: {list(OCC3D_CLASSES)}")
    return [OCC3D_CLASSES.index(n) for n in names]


def reach_counts(logits: Tensor, semantics: Tensor, mask: Tensor, class_ids: list[int], free: int = -1) -> Tensor:
    """(6, K) float64 sums inside ``mask``: over each class's voxels, the voxel count, predicted right,
    predicted free, summed probability of the class; then over the voxels *predicted* as the class,
    their count and how many of them are free in the labels.

    Args:
        logits: (C+1, X, Y, Z); semantics: (X, Y, Z) int labels; mask: (X, Y, Z) bool.
    """
    prob, pred = logits.softmax(0), logits.argmax(0)
    free = free % logits.shape[0]
    mask = mask.bool()
    out = torch.zeros(6, len(class_ids), dtype=torch.float64)
    for j, c in enumerate(class_ids):
        sel = (semantics == c) & mask
        out[0, j] = sel.sum()
        out[1, j] = (sel & (pred == c)).sum()
        out[2, j] = (sel & (pred == free)).sum()
        out[3, j] = prob[c][sel].double().sum()
        said = (pred == c) & mask
        out[4, j] = said.sum()
        out[5, j] = (said & (semantics == free)).sum()
    return out


def class_reach(ckpts: dict[str, str], index: str, split: str = "val", classes=REACH_CLASSES,
                max_samples: int = 8, ranges: tuple[float, ...] | None = None) -> dict[str, dict[str, dict]]:
    """Per checkpoint and class: over the class's voxels inside mask_camera, the share predicted as
    the class (``right``), the share predicted free (``free``) and the mean predicted probability of
    the class (``p_gt``) - does a model know an object is there even where the argmax says free? - and,
    over the voxels it predicts as the class, the share that are the class (``precision``) and the share
    that are free in the labels (``on_free``) - is its IoU lost to misses or to voxels it paints? - and
    the class's IoU over those voxels (``iou``, the Occ3D metric's over the same samples).

    With ``ranges`` (ascending edges in metres, e.g. ``(0, 8, 14, 20, 30)``) each class also gets
    ``by_range``: the same counts for the voxels whose centre lies at a horizontal distance from the
    ego origin in ``[edge_i, edge_i+1)``, keyed ``"lo-hi"`` - does a model lose an object near or far?

    Samples are spread evenly over the split (at most ``max_samples``).
    """
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import predict_logits
    from radocc.engine.run import build_model, data_config, load_checkpoint

    ids = _class_index(classes)
    edges = list(ranges or ())
    if edges and (len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])) or edges[0] < 0):
        raise ValueError(f"ranges must be at least two ascending distances >= 0 in metres, got {edges}")
    bounds = list(zip(edges, edges[1:]))

    def shares(acc: Tensor, j: int) -> dict[str, float]:
        n, said = float(acc[0, j]) or 1.0, float(acc[4, j]) or 1.0
        union = float(acc[0, j] + acc[4, j] - acc[1, j]) or 1.0
        return {"voxels": float(acc[0, j]), "right": float(acc[1, j]) / n, "free": float(acc[2, j]) / n,
                "p_gt": float(acc[3, j]) / n, "predicted": float(acc[4, j]), "precision": float(acc[1, j]) / said,
                "on_free": float(acc[5, j]) / said, "iou": float(acc[1, j]) / union}

    out: dict[str, dict[str, dict]] = {}
    for name, path in ckpts.items():
        cfg, stage, state = load_checkpoint(path)
        model = build_model(cfg, stage, state, where=str(path)).eval()
        ds = OccDataset(index, split, data_config(cfg, stage, False), train=False)
        dist = cfg.grid.build().centers()[..., :2].norm(dim=-1)  # (X, Y, Z) horizontal distance from the ego origin
        bands = [torch.ones_like(dist, dtype=torch.bool)] + [(dist >= lo) & (dist < hi) for lo, hi in bounds]
        acc = torch.zeros(len(bands), 6, len(ids), dtype=torch.float64)  # [all, ranges...] x reach_counts' rows
        for i in spread(len(ds), max_samples):
            b = collate([ds[i]])
            logits, sem, mask = predict_logits(model, stage, b)[0], b["semantics"][0], b["mask_camera"][0].bool()
            for r, band in enumerate(bands):
                acc[r] += reach_counts(logits, sem, mask & band, ids)
        out[name] = {cls: shares(acc[0], j) for j, cls in enumerate(classes)}
        for j, cls in enumerate(classes):
            if bounds:
                out[name][cls]["by_range"] = {f"{lo:g}-{hi:g}": shares(acc[1 + r], j) for r, (lo, hi) in enumerate(bounds)}
    return out


def depth_quality(probs: Tensor, bins: Tensor, depths: Tensor, step: float) -> dict[str, float]:
    """How well an LSS lift's depth distributions place the LiDAR returns.

    Args:
        probs: (P, D) depth distribution of each feature pixel (softmax over the bins).
        bins: (P,) target bin of each pixel (:func:`radocc.ops.depth.depth_bin_index`), -1 = no return.
        depths: (D,) near edge of each bin (m); step: bin size (m).
    Returns:
        ``pixels`` with a return; ``bce`` the depth loss (:func:`radocc.engine.module.depth_loss`'s
        value, uniform = -log(1/D) + (D-1) log(D/(D-1))); ``p_true`` mean probability of the true bin;
        ``within_1m`` / ``within_2m`` share whose most likely bin lies within 1 / 2 m of the true one;
        ``abs_rel`` mean |E[d] - d| / d with bin centres, d the true bin's centre.
    """
    fg = bins >= 0
    p, k = probs[fg].double(), bins[fg]
    n = int(fg.sum())
    if n == 0:
        return {"pixels": 0, "bce": float("nan"), "p_true": float("nan"), "within_1m": float("nan"),
                "within_2m": float("nan"), "abs_rel": float("nan")}
    from radocc.engine.module import depth_loss

    bce = depth_loss(p.T[None, None, :, :, None], k.view(1, 1, -1, 1))  # as (B, N, D, h, w) with h = P, w = 1
    centres = depths.double() + step / 2
    off = (p.argmax(1) - k).abs().double() * step
    true_d = centres[k]
    return {"pixels": n, "bce": float(bce), "p_true": float(p.gather(1, k[:, None]).mean()),
            "within_1m": float((off <= 1.0).double().mean()), "within_2m": float((off <= 2.0).double().mean()),
            "abs_rel": float(((p @ centres - true_d).abs() / true_d).mean())}


def depth_quality_by_class(probs: Tensor, bins: Tensor, classes: Tensor, depths: Tensor, step: float,
                           min_pixels: int = 1) -> dict[str, dict[str, float]]:
    """:func:`depth_quality` of the pixels of each lidarseg class (``classes`` (P,) int 1..16, 0 = none),
    keyed by the class's name, for the classes with at least ``min_pixels`` pixels that have a target."""
    from radocc.metrics.occupancy import LIDARSEG_CLASSES

    out = {}
    for c, name in enumerate(LIDARSEG_CLASSES, start=1):
        sel = (classes == c) & (bins >= 0)
        if int(sel.sum()) >= min_pixels:
            out[name] = depth_quality(probs[sel], bins[sel], depths, step)
    return out


def lift_depth(ckpts: dict[str, str], index: str, split: str = "train", max_samples: int = 8,
               by_class: bool = False) -> dict[str, dict[str, float]]:
    """:func:`depth_quality` of each LSS student checkpoint's lift against the keyframe LiDAR returns
    (the targets of ``lambda_depth``), on ``max_samples`` samples spread over ``split``. ``by_class``
    adds a row ``"NAME / CLASS"`` per lidarseg class: the pixels whose nearest lidarseg point in the
    feature pixel's patch has that class (samples without lidarseg labels add none)."""
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.module import depth_targets, student_inputs
    from radocc.engine.run import build_model, data_config, load_checkpoint

    out = {}
    for name, path in ckpts.items():
        cfg, stage, state = load_checkpoint(path)
        if stage == "teacher" or cfg.student.kind != "lss":
            what = "teacher" if stage == "teacher" else f"{cfg.student.kind} student"
            raise ValueError(f"{name}={path}: --depth needs an LSS student checkpoint (this one is a {what})")
        model = build_model(cfg, stage, state, where=str(path)).eval()
        ds = OccDataset(index, split, data_config(cfg, stage, False), train=False)
        probs, bins, classes = [], [], []
        for i in spread(len(ds), max_samples):
            b = collate([ds[i]])
            with torch.no_grad():
                d = model(**student_inputs(model, b))["depth"]  # (1, N, D, h, w)
            probs.append(d.movedim(2, -1).reshape(-1, d.shape[2]))
            bins.append(depth_targets(b, cfg.student, tuple(d.shape[-2:])).reshape(-1))
            if by_class:
                classes.append(_patch_classes(b, tuple(d.shape[-2:])).reshape(-1))
        s = cfg.student
        p, k = torch.cat(probs), torch.cat(bins)
        out[name] = depth_quality(p, k, model.view.depths, s.depth_step)
        if by_class:
            for cls, q in depth_quality_by_class(p, k, torch.cat(classes), model.view.depths, s.depth_step).items():
                out[f"{name} / {cls}"] = q
    return out


def _patch_classes(batch: dict, feat_hw: tuple[int, int]) -> Tensor:
    """(N, h, w) lidarseg class of the nearest keyframe lidarseg point in each feature pixel's patch (0 = none)."""
    from radocc.ops.depth import pixel_maps_from_points

    n = batch["K"].shape[1]
    if "lidarseg_points" not in batch:
        return torch.zeros(n, *feat_hw, dtype=torch.long)
    _, c = pixel_maps_from_points(batch["lidarseg_points"][0].to(batch["K"].dtype), batch["lidarseg_labels"][0],
                                  batch["K"][0], batch["cam2ego"][0], batch["img_aug"][0], batch["bda"][0],
                                  tuple(batch["images"].shape[-2:]), feat_hw=feat_hw)
    return c


def depth_table(res: dict) -> str:
    lines = ["| model | pixels | depth BCE | p(true bin) | argmax within 1 m | within 2 m | abs rel |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in res.items():
        lines.append(f"| {name} | {r['pixels']} | {r['bce']:.2f} | {r['p_true']:.3f} | {100 * r['within_1m']:.0f}% | "
                     f"{100 * r['within_2m']:.0f}% | {r['abs_rel']:.3f} |")
    return "\n".join(lines) + "\n"


def lift_reach(cfg, index: str, split: str = "train", upsamples=(1, 2, 4), max_samples: int = 8) -> dict[int, dict[str, float]]:
    """Share of each class's voxels inside mask_camera that at least one frustum point of the
    student's LSS lift falls into, for each ``lift_upsample`` (depth bins and image size from ``cfg``).
    A voxel no frustum point reaches gets no image feature before the 3D convolutions."""
    from radocc.classes import OCC3D_CLASSES
    from radocc.data.dataset import OccDataset, collate
    from radocc.engine.run import data_config
    from radocc.models.student import lift_feature_shape
    from radocc.ops.voxel_pool import frustum_points, voxel_pool_index

    grid, s = cfg.grid.build(), cfg.student
    depths = torch.arange(s.depth_min, s.depth_max, s.depth_step)
    ds = OccDataset(index, split, data_config(cfg, "baseline", False), train=False)
    tot = torch.zeros(len(OCC3D_CLASSES), dtype=torch.float64)
    hit = {up: torch.zeros_like(tot) for up in upsamples}
    for i in spread(len(ds), max_samples):  # each sample loaded once, for every upsampling
        b = collate([ds[i]])
        H, W = b["images"].shape[-2:]
        sem, mask = b["semantics"][0].reshape(-1), b["mask_camera"][0].reshape(-1).bool()
        tot += torch.bincount(sem[mask], minlength=len(OCC3D_CLASSES)).double()
        for up in upsamples:
            pts = frustum_points(b["K"], b["cam2ego"], b["img_aug"], b["bda"], lift_feature_shape((H, W), up, s.neck_stride), (H, W), depths)
            idx, inside = voxel_pool_index(pts, grid)
            touched = torch.zeros(grid.num_voxels, dtype=torch.bool)
            touched[idx[inside]] = True
            hit[up] += torch.bincount(sem[mask & touched], minlength=len(OCC3D_CLASSES)).double()
    return {up: {c: float(hit[up][k] / tot[k]) for k, c in enumerate(OCC3D_CLASSES) if tot[k] > 0} for up in upsamples}


def reach_table(res: dict) -> str:
    classes = list(next(iter(res.values())))
    head = "| model | " + " | ".join(f"{c}: right / free / mean p / precision (on free)" for c in classes) + " |"
    lines = [head, "| --- |" + " --- |" * len(classes)]
    for name, r in res.items():
        lines.append(f"| {name} | " + " | ".join(f"{100 * r[c]['right']:.0f}% / {100 * r[c]['free']:.0f}% / {r[c]['p_gt']:.2f}"
                                              f" / {100 * r[c]['precision']:.0f}% ({100 * r[c]['on_free']:.0f}%)"
                                              for c in classes) + " |")
    return "\n".join(lines) + "\n"


def reach_range_table(res: dict) -> str:
    """The ``by_range`` counts of :func:`class_reach`: a row per model and range, right / free / IoU (voxels)."""
    classes = list(next(iter(res.values())))
    lines = ["| model | range (m) | " + " | ".join(f"{c}: right / free / IoU (voxels)" for c in classes) + " |",
             "| --- | --- |" + " --- |" * len(classes)]
    for name, r in res.items():
        for k in r[classes[0]]["by_range"]:
            cells = [r[c]["by_range"][k] for c in classes]
            lines.append(f"| {name} | {k} | " + " | ".join(f"{100 * v['right']:.0f}% / {100 * v['free']:.0f}% / {100 * v['iou']:.1f} "
                                                         f"({v['voxels']:.0f})"
                                                         for v in cells) + " |")
    return "\n".join(lines) + "\n"


def lift_reach_table(res: dict) -> str:
    classes = list(next(iter(res.values())))
    lines = ["| lift_upsample | " + " | ".join(classes) + " |", "| --- |" + " --- |" * len(classes)]
    for up, r in res.items():
        lines.append(f"| {up} | " + " | ".join(f"{100 * r[c]:.0f}%" for c in classes) + " |")
    return "\n".join(lines) + "\n"
