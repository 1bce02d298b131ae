"""Renderer numbers: hand-computed transmittance, closed forms, exact faces, gradchecks, cross-paths."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from radocc.data.cameras import nuscenes_rig
from radocc.ops import (
    Rays,
    VoxelGrid,
    density_from_labels,
    density_from_logits,
    generate_rays,
    make_samples,
    packed_to_padded,
    render_samples,
    render_volume,
    render_weight_from_density,
    sample_uniform,
    semantics_from_logits,
)
from radocc.ops.render import accumulate_along_rays, sample_density


def _rays(o, d, batch=None):
    o = torch.as_tensor(o, dtype=torch.float32).reshape(-1, 3)
    d = F.normalize(torch.as_tensor(d, dtype=torch.float32).reshape(-1, 3), dim=-1)
    b = torch.zeros(len(o), dtype=torch.long) if batch is None else torch.as_tensor(batch)
    return Rays(o, d, b, torch.zeros(len(o), dtype=torch.long))


def test_hand_computed_transmittance():
    # ray 0: sigma (0.5, 2, 1), delta (1, 0.5, 2) -> tau (0.5, 1, 2); ray 1: no samples; ray 2: one sample
    t0 = torch.tensor([0.0, 1.0, 1.5, 3.0], dtype=torch.float64)
    t1 = torch.tensor([1.0, 1.5, 3.5, 3.2], dtype=torch.float64)
    sig = torch.tensor([0.5, 2.0, 1.0, 5.0], dtype=torch.float64)
    ray = torch.tensor([0, 0, 0, 2])
    w, T, esc = render_weight_from_density(t0, t1, sig, ray, 3)
    e = math.exp
    assert torch.allclose(T, torch.tensor([1.0, e(-0.5), e(-1.5), 1.0], dtype=torch.float64))
    expected_w = [1 - e(-0.5), e(-0.5) * (1 - e(-1)), e(-1.5) * (1 - e(-2)), 1 - e(-1)]
    assert torch.allclose(w, torch.tensor(expected_w, dtype=torch.float64))
    assert torch.allclose(esc, torch.tensor([e(-3.5), 1.0, e(-1.0)], dtype=torch.float64))
    # a ray's weights and its escaped mass add up to 1
    assert torch.allclose(w[:3].sum() + esc[0], torch.tensor(1.0, dtype=torch.float64))


def test_hard_slab_renders_at_its_face_exactly():
    grid = VoxelGrid.from_shape((20, 4, 4), (0, 0, 0), 0.5)
    dens = torch.zeros(1, *grid.shape)
    dens[0, 12:] = 1e4  # slab x >= 6.0 m
    o = torch.tensor([0.3, 1.1, 1.0]).expand(5, 3)
    d = torch.tensor([[1.0, 0, 0], [1.0, 0.1, 0.05], [1.0, -0.15, 0.1], [1.0, 0.0, -0.15], [1, 0.13, 0.13]])
    rays = _rays(o, d)
    expected = (6.0 - 0.3) / rays.directions[:, 0]
    out = render_volume(dens, None, rays, grid, sampler="voxel")
    # exact integral: termination 1/sigma = 0.1 mm behind the face
    assert torch.allclose(out.depth, expected + 1e-4, atol=2e-5)
    assert torch.allclose(out.escaped, torch.zeros(5), atol=1e-12)
    nearest = render_volume(dens, None, rays, grid, sampler="uniform", step_size=0.002, interpolation="nearest")
    assert (nearest.depth - expected).abs().max() < 0.002


def test_constant_density_closed_form():
    sigma = 0.3
    grid = VoxelGrid.from_shape((10, 10, 10), (-5, -5, -5), 1.0)
    dens = torch.full((1, *grid.shape), sigma, dtype=torch.float64)
    torch.manual_seed(0)
    rays = _rays(torch.rand(20, 3) * 4 - 2, torch.randn(20, 3))
    rays = Rays(rays.origins.double(), rays.directions.double(), rays.batch, rays.view)
    for kwargs in (dict(sampler="voxel"), dict(sampler="uniform", step_size=0.05, interpolation="nearest")):
        out = render_volume(dens, None, rays, grid, **kwargs)
        s = out.samples
        L = torch.zeros(20, dtype=torch.float64).index_add(0, s.ray_indices, s.t_ends - s.t_starts)
        assert torch.allclose(out.escaped, torch.exp(-sigma * L))
        assert torch.allclose(out.transmittance, torch.exp(-sigma * s.t_starts))  # origins inside: t_near = 0
        if kwargs["sampler"] == "voxel":
            closed = (1 - torch.exp(-sigma * L) * (1 + sigma * L)) / sigma  # int_0^L t sigma e^{-sigma t} dt
            assert torch.allclose(out.depth, closed)
        w_sum = torch.zeros(20, dtype=torch.float64).index_add(0, s.ray_indices, out.weights)
        assert torch.allclose(w_sum + out.escaped, torch.ones(20, dtype=torch.float64))


def test_prob_density_gives_alpha_equal_to_occupancy_over_one_voxel():
    grid = VoxelGrid.from_shape((4, 1, 1), (0, 0, 0), 0.4)
    logits = torch.zeros(1, 18, 4, 1, 1, dtype=torch.float64)
    # p_free = 0.3 in voxel 1: logit_free = log(0.3 / 0.7 * 17)
    logits[0, 17, 1] = math.log(0.3 / 0.7 * 17)
    logits[0, 17, [0, 2, 3]] = 50.0  # free
    sigma = density_from_logits(logits, "prob", voxel_size=0.4)
    rays = _rays([[0.0, 0.2, 0.2]], [[1.0, 0, 0]])
    rays = Rays(rays.origins.double(), rays.directions.double(), rays.batch, rays.view)
    out = render_volume(sigma, None, rays, grid, sampler="voxel")
    assert torch.isclose(out.weights[1], torch.tensor(0.7, dtype=torch.float64), atol=1e-9)
    soft = density_from_logits(logits, "softplus")
    assert torch.allclose(soft, F.softplus(-logits[:, 17]))
    assert semantics_from_logits(logits).shape == (1, 17, 4, 1, 1)
    with pytest.raises(ValueError, match="density mode"):
        density_from_logits(logits, "relu")


def _naive_alg1(density, semantics, rays, grid, step, far):
    """Independent reference: grid_sample(align_corners=False, zeros) at every step (B = 1)."""
    n = int(math.ceil(far / step))
    t = (torch.arange(n, dtype=density.dtype) + 0.5) * step
    pts = rays.origins[:, None] + t[None, :, None] * rays.directions[:, None]
    lo, hi = grid.lower_tensor(dtype=density.dtype), grid.upper_tensor(dtype=density.dtype)
    g = ((pts - lo) / (hi - lo) * 2 - 1).flip(-1).view(1, 1, len(rays), n, 3)
    sig = F.grid_sample(density[:, None], g, align_corners=False).view(len(rays), n)
    sig = sig * ((pts >= lo) & (pts < hi)).all(-1)  # DESIGN.md: no density outside the box
    sem = F.grid_sample(semantics, g, align_corners=False).view(semantics.shape[1], len(rays), n).permute(1, 2, 0)
    tau = sig * step
    w = torch.exp(-(torch.cumsum(tau, 1) - tau)) * (1 - torch.exp(-tau))
    return (w * t).sum(1), (w[..., None] * sem).sum(1), torch.exp(-tau.sum(1))


def test_uniform_equals_grid_sample_alg1():
    torch.manual_seed(1)
    grid = VoxelGrid.from_shape((8, 6, 4), (-2, -1.5, -1), 0.5)
    dens = torch.rand(1, *grid.shape, dtype=torch.float64) * 3
    sem = torch.randn(1, 5, *grid.shape, dtype=torch.float64)
    rays = _rays(torch.rand(30, 3) * 2 - 1, torch.randn(30, 3))
    rays = Rays(rays.origins.double(), rays.directions.double(), rays.batch, rays.view)
    out = render_volume(dens, sem, rays, grid, sampler="uniform", step_size=0.05)
    d_ref, s_ref, e_ref = _naive_alg1(dens, sem, rays, grid, 0.05, far=10.0)
    assert torch.allclose(out.depth, d_ref, atol=1e-10)
    assert torch.allclose(out.semantics, s_ref, atol=1e-10)
    assert torch.allclose(out.escaped, e_ref, atol=1e-10)


def test_uniform_nearest_converges_to_voxel():
    torch.manual_seed(2)
    grid = VoxelGrid.from_shape((6, 6, 4), (0, 0, 0), 0.5)
    dens = torch.rand(1, *grid.shape, dtype=torch.float64) * 2
    sem = torch.randn(1, 3, *grid.shape, dtype=torch.float64)
    rays = _rays(torch.rand(40, 3) * torch.tensor([3.0, 3.0, 2.0]), torch.randn(40, 3))
    rays = Rays(rays.origins.double(), rays.directions.double(), rays.batch, rays.view)
    exact = render_volume(dens, sem, rays, grid, sampler="voxel")
    errors = []
    for step in (0.1, 0.03, 0.01, 0.003):
        u = render_volume(dens, sem, rays, grid, sampler="uniform", step_size=step, interpolation="nearest")
        errors.append(max((u.depth - exact.depth).abs().max().item(), (u.semantics - exact.semantics).abs().max().item(),
                          (u.escaped - exact.escaped).abs().max().item()))
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 5e-3, errors


def test_half_voxel_convention_box_faces_within_1cm():
    grid = VoxelGrid.occ3d()
    dens = torch.zeros(1, *grid.shape)
    dens[0, 110:115, 95:105, 2:6] = 1e4  # box x in [4, 6], y in [-2, 2], z in [-0.2, 1.4]
    rays = _rays([[0.0, 0.0, 0.5], [0.0, 0.3, 0.7], [5.0, 0.0, 4.0]], [[1.0, 0, 0], [1.0, 0.05, 0.02], [0.01, 0.02, -1]])
    out = render_volume(dens, None, rays, grid, sampler="voxel")
    d = rays.directions
    expected = torch.stack([4.0 / d[0, 0], 4.0 / d[1, 0], (4.0 - 1.4) / -d[2, 2]])
    assert (out.depth - expected).abs().max() < 0.01
    # trilinear (Alg. 1) density crosses half the box density exactly at the face
    s = sample_uniform(rays, grid, step_size=0.001)
    sig = sample_density(dens, s)
    for r in range(3):
        m = s.ray_indices == r
        first = torch.nonzero(sig[m] >= 0.5e4)[0, 0]
        assert abs(s.t_points[m][first].item() - expected[r].item()) < 0.01


def test_two_volumes_in_a_batch():
    grid = VoxelGrid.from_shape((8, 2, 2), (0, 0, 0), 1.0)
    dens = torch.zeros(2, *grid.shape)
    dens[0, 3:] = 1e4
    dens[1, 6:] = 1e4
    sem = torch.zeros(2, 2, *grid.shape)
    sem[0, 0] = 1.0
    sem[1, 1] = 1.0
    rays = _rays([[0.5, 1, 1]] * 2, [[1.0, 0, 0]] * 2, batch=[0, 1])
    for sampler in ("voxel", "uniform"):
        out = render_volume(dens, sem, rays, grid, sampler=sampler, step_size=0.01, interpolation="nearest")
        assert torch.allclose(out.depth, torch.tensor([2.5, 5.5]), atol=0.01)
        assert torch.allclose(out.semantics, torch.tensor([[1.0, 0.0], [0.0, 1.0]]), atol=1e-3)


def _tiny_problem(seed=0):
    g = torch.Generator().manual_seed(seed)
    grid = VoxelGrid.from_shape((3, 3, 2), (0, 0, 0), 1.0)
    dens = torch.rand(2, *grid.shape, generator=g, dtype=torch.float64)
    sem = torch.randn(2, 2, *grid.shape, generator=g, dtype=torch.float64)
    o = torch.rand(6, 3, generator=g, dtype=torch.float64) * torch.tensor([3.0, 3.0, 2.0], dtype=torch.float64)
    o[0] = torch.tensor([-1.0, 1.3, 0.7], dtype=torch.float64)  # starts outside the box
    d = F.normalize(torch.randn(6, 3, generator=g, dtype=torch.float64), dim=-1)
    d[0] = F.normalize(torch.tensor([1.0, 0.2, 0.1], dtype=torch.float64), dim=0)
    rays = Rays(o, d, torch.tensor([0, 1, 0, 1, 0, 1]), torch.zeros(6, dtype=torch.long))
    return grid, dens, sem, rays


@pytest.mark.parametrize(
    "kwargs",
    [dict(sampler="voxel"), dict(sampler="uniform", step_size=0.3),
     dict(sampler="uniform", step_size=0.3, interpolation="nearest")],
)
def test_gradcheck_float64(kwargs):
    grid, dens, sem, rays = _tiny_problem()
    samples = make_samples(rays, grid, **kwargs)

    def f(raw_density, semantics):
        out = render_samples(F.softplus(raw_density), semantics, samples)
        return out.depth, out.semantics, out.escaped, out.weights

    assert torch.autograd.gradcheck(f, (dens.clone().requires_grad_(), sem.clone().requires_grad_()), eps=1e-6, atol=1e-6)


@pytest.mark.parametrize("sampler", ["voxel", "uniform"])
def test_fast_accumulation_matches_plain_autograd_reference(sampler):
    """The chunked custom autograd path against a pure-PyTorch gather of every corner."""
    grid, dens, sem, rays = _tiny_problem(3)
    samples = make_samples(rays, grid, sampler, step_size=0.1)
    w = torch.rand(samples.num_samples, dtype=torch.float64, requires_grad=True)
    sem = sem.requires_grad_()
    out = accumulate_along_rays(w, sem, samples)
    # reference: explicit trilinear/voxel lookup of every corner, then a weighted segment sum
    if samples.lookup == "voxel":
        vals = sem.movedim(1, -1).reshape(-1, sem.shape[1])[samples.index] * samples.coef
    else:
        x, y, z = grid.shape
        p = F.pad(sem, (1, 1, 1, 1, 1, 1)).movedim(1, -1).reshape(2, -1, sem.shape[1])
        qx, qy, qz = x + 1, y + 1, z + 1
        b = samples.index // (qx * qy * qz)
        q = samples.index % (qx * qy * qz)
        ix, iy, iz = q // (qy * qz), (q // qz) % qy, q % qz
        vals = 0
        for k in range(8):
            dx, dy, dz = (k >> 2) & 1, (k >> 1) & 1, k & 1
            flat = ((ix + dx) * (y + 2) + iy + dy) * (z + 2) + iz + dz
            vals = vals + p[b, flat] * samples.coef[:, k : k + 1]
    ref = torch.zeros(len(rays), sem.shape[1], dtype=torch.float64).index_add(0, samples.ray_indices, w[:, None] * vals)
    assert torch.allclose(out, ref)
    g = torch.randn_like(out)
    gw, gs = torch.autograd.grad((out * g).sum(), (w, sem))
    rw, rs = torch.autograd.grad((ref * g).sum(), (w, sem))
    assert torch.allclose(gw, rw) and torch.allclose(gs, rs)


@pytest.mark.parametrize("sampler", ["voxel", "uniform", "fixed"])
def test_fused_compositing_equals_the_plain_autograd_reference(sampler):
    """composite() (one pass, analytic backward) against render_weight_from_density plus the depth sum
    written with plain autograd: values, gradients of every output, and a float64 gradcheck."""
    from radocc.ops.render import _interval_expectation, composite

    grid, _, _, rays = _tiny_problem(5)
    samples = make_samples(rays, grid, sampler, step_size=0.1, depth_scale=torch.ones(len(rays), dtype=torch.float64))
    g = torch.Generator().manual_seed(1)
    sig = (torch.rand(samples.num_samples, generator=g, dtype=torch.float64) * 4).requires_grad_()
    sig.data[::7] = 1e-6  # nearly free samples: tau < 1e-4 takes the small-tau branches of h and h'
    # (at exactly tau = 0 the weight is cut to 0 and the reference's depth gradient loses the term
    # through it; the fused backward keeps that term, the exact derivative, so they differ there only)
    t0, t1 = samples.t_starts.double(), samples.t_ends.double()

    def reference(sigmas):
        w, T, esc = render_weight_from_density(t0, t1, sigmas, samples.ray_indices, samples.num_rays,
                                               samples.ray_offsets, samples.ray_counts)
        c = (w * t0 + T * (t1 - t0) * _interval_expectation(sigmas * (t1 - t0)) if samples.exact
             else w * samples.t_points.double())
        return w, T, esc, torch.zeros(samples.num_rays, dtype=torch.float64).index_add(0, samples.ray_indices, c)

    fused, ref = composite(sig, samples, t0, t1), reference(sig)
    for a, b in zip(fused, ref):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)
    ups = [torch.randn(x.shape, generator=g, dtype=torch.float64) for x in ref]
    (ga,) = torch.autograd.grad(sum((x * u).sum() for x, u in zip(fused, ups)), sig)
    (gb,) = torch.autograd.grad(sum((x * u).sum() for x, u in zip(ref, ups)), sig)
    torch.testing.assert_close(ga, gb, rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(lambda x: composite(x, samples, t0, t1), (sig,))


def test_dual_table_equals_stacked_corner_slices_and_its_gradient():
    from radocc.ops.render import lookup_table

    v = torch.randn(2, 3, 4, 5, 3, dtype=torch.float64, requires_grad=True)
    p = F.pad(v, (1, 1, 1, 1, 1, 1))
    corners = [p[:, :, dx : dx + 5, dy : dy + 6, dz : dz + 4] for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
    ref = torch.stack(corners, dim=-1).permute(0, 2, 3, 4, 5, 1).reshape(-1, 8, 3)
    out = lookup_table(v, "dual")
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    up = torch.randn_like(ref)
    torch.testing.assert_close(torch.autograd.grad((out * up).sum(), v)[0], torch.autograd.grad((ref * up).sum(), v)[0])
    assert torch.autograd.gradcheck(lambda t: lookup_table(t, "dual"), (v,))


def test_early_stop_error_is_bounded():
    torch.manual_seed(4)
    grid = VoxelGrid.from_shape((20, 20, 4), (-5, -5, -1), 0.5)
    logits = torch.randn(1, 18, *grid.shape)
    dens, sem = density_from_logits(logits, voxel_size=0.5), semantics_from_logits(logits)
    rays = _rays(torch.zeros(50, 3), torch.randn(50, 3))
    full = render_volume(dens, sem, rays, grid)
    eps = 1e-3
    cut = render_volume(dens, sem, rays, grid, early_stop_eps=eps)
    assert torch.equal(full.depth, cut.depth) and torch.equal(full.weights, cut.weights)
    assert (full.semantics - cut.semantics).abs().max() <= eps * sem.abs().max()
    assert (full.semantics - cut.semantics).abs().max() > 0


def test_packed_to_padded_round_trip():
    ray = torch.tensor([0, 0, 2, 2, 2])
    vals = torch.arange(5.0)
    padded, mask = packed_to_padded(vals, ray, 3)
    assert padded.tolist() == [[0, 1, 0], [0, 0, 0], [2, 3, 4]]
    assert mask.sum() == 5 and torch.equal(padded[mask], vals)


def test_bad_inputs_are_refused():
    grid = VoxelGrid.from_shape((4, 4, 2), (0, 0, 0), 1.0)
    rays = _rays([[0.5, 0.5, 0.5]], [[1.0, 0, 0]], batch=[1])
    with pytest.raises(ValueError, match=r"density must be \(B, 4, 4, 2\)"):
        render_volume(torch.zeros(1, 4, 4, 3), None, rays, grid)
    with pytest.raises(ValueError, match="semantics must be"):
        render_volume(torch.zeros(2, 4, 4, 2), torch.zeros(1, 3, 4, 4, 2), rays, grid)
    with pytest.raises(ValueError, match="rays.batch refers to volume 1"):
        render_volume(torch.zeros(1, 4, 4, 2), None, rays, grid)
    with pytest.raises(ValueError, match="sampler must be"):
        render_volume(torch.zeros(2, 4, 4, 2), None, rays, grid, sampler="cone")
    with pytest.raises(ValueError, match="step_size"):
        render_volume(torch.zeros(2, 4, 4, 2), None, rays, grid, sampler="uniform", step_size=0)


def _brute_force_first_hit(occ, grid, o, d, step=0.002, t_max=60.0):
    """Independent numpy march: first distance at which the point is in an occupied voxel."""
    lo, vs, shape = np.array(grid.lower), np.array(grid.voxel_size), np.array(grid.shape)
    t = np.arange(0.0, t_max, step)
    out = np.full(len(o), np.inf)
    hit_idx = np.zeros((len(o), 3), dtype=int)
    for r in range(len(o)):
        p = o[r][None] + t[:, None] * d[r][None]
        ijk = np.floor((p - lo) / vs).astype(int)
        inside = np.all((ijk >= 0) & (ijk < shape), axis=1)
        ijk_c = np.clip(ijk, 0, shape - 1)
        occupied = inside & occ[ijk_c[:, 0], ijk_c[:, 1], ijk_c[:, 2]]
        k = np.argmax(occupied)
        if occupied[k]:
            out[r] = t[k]
            hit_idx[r] = ijk_c[k]
    return out, hit_idx


def test_real_occ3d_labels_rays_hit_the_ground_where_geometry_says(occ3d_sample):
    grid = VoxelGrid.occ3d()
    labels = torch.from_numpy(occ3d_sample["semantics"]).long()
    dens = density_from_labels(labels[None])
    K, T = nuscenes_rig(36, 64)
    T[:, :3, 3] = torch.tensor([0.0, 0.0, 1.5])  # all six cameras 1.5 m above the ego origin
    o, d = generate_rays(K[None], T[None], 36, 64)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    down = d[:, 2] < -0.05
    o, d = o[down], d[down]
    rays = Rays(o, d, torch.zeros(len(o), dtype=torch.long), torch.zeros(len(o), dtype=torch.long))
    out = render_volume(dens, None, rays, grid, sampler="voxel")
    hit = out.escaped < 1e-6
    bf, ijk = _brute_force_first_hit(labels.numpy() != 17, grid, o.double().numpy(), d.double().numpy())
    bf = torch.from_numpy(bf).float()
    assert torch.equal(hit, torch.isfinite(bf))
    assert ((out.depth - bf)[hit]).abs().max() < 0.003  # 2 mm march step + 1/sigma
    # rays whose first hit is a ground class, entered through its top face: depth = height / -d_z
    ground = torch.isin(labels[ijk[:, 0], ijk[:, 1], ijk[:, 2]], torch.tensor([11, 12, 13, 14]))
    z_top = -1.0 + 0.4 * (torch.from_numpy(ijk[:, 2]) + 1)
    plane = (1.5 - z_top) / -d[:, 2]
    end = o + (out.depth - 1e-3)[:, None] * d  # just before the surface
    through_top = (end[:, 2] >= z_top - 1e-3) & hit & ground
    assert through_top.sum() > 0.5 * len(o), "most downward rays should land on the ground"
    assert ((out.depth - plane)[through_top]).abs().max() < 0.01


def test_fixed_sampler_is_the_authors_n_samples_at_z_depth_steps():
    from radocc.ops import authors_num_samples, authors_step, sample_fixed

    occ3d = VoxelGrid.occ3d()
    assert authors_num_samples(occ3d) == 287 and authors_step(occ3d) == pytest.approx(0.2)
    mini = VoxelGrid((-20.0, -20.0, -1.0), (20.0, 20.0, 5.4), (0.4, 0.4, 0.8))
    # N = int(norm([51, 51, 5]) / 0.5) + 1; voxel = cbrt of the mean voxel volume (0.128 m^3)
    assert authors_num_samples(mini) == int(math.sqrt(51**2 + 51**2 + 5**2) / 0.5) + 1 == 145
    assert authors_step(mini) == pytest.approx(0.5 * 0.128 ** (1 / 3))
    grid = VoxelGrid((-2.0, -2.0, -1.0), (2.0, 2.0, 1.0), (0.4, 0.4, 0.4))
    rays = _rays([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]], [[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]])
    scale = torch.tensor([1.0, math.sqrt(2.0)])
    s = sample_fixed(rays, grid, 0.3, 12, scale)
    assert s.num_samples == 24 and s.ray_counts.tolist() == [12, 12] and s.ray_offsets.tolist() == [0, 12]
    k = torch.arange(12, dtype=torch.float32)
    assert torch.allclose(s.t_points[:12], 0.3 * k) and torch.allclose(s.t_points[12:], 0.3 * math.sqrt(2.0) * k)
    assert torch.allclose(s.t_ends - s.t_starts, torch.full((24,), 0.3))  # the authors' interval, every sample
    # ray 0 is inside up to x = 1.8 (samples 0..6), ray 1 up to z = 0.9 (its z-depth steps are 0.3 in y and z: 0..3)
    inside = s.coef.abs().sum(1) > 0
    assert inside[:12].tolist() == [True] * 7 + [False] * 5
    assert inside[12:].tolist() == [True] * 4 + [False] * 8
    # constant density sigma (no sample of ray 0 is within half a voxel of a face): w_k = T_k (1 - e^{-0.3 sigma}),
    # zero outside, every bin present
    density = torch.full((1, *grid.shape), 2.0)
    out = render_samples(density, None, s)
    a = 1 - math.exp(-0.6)
    expect = [(1 - a) ** i * a for i in range(7)] + [0.0] * 5
    assert torch.allclose(out.weights[:12], torch.tensor(expect), atol=1e-6)
    assert out.escaped[0].item() == pytest.approx((1 - a) ** 7, rel=1e-5)
    # keep_outside=False: only the samples inside, each ray's in order; the same weights and escaped mass
    kept = sample_fixed(rays, grid, 0.3, 12, scale, keep_outside=False)
    assert kept.ray_counts.tolist() == [7, 4] and kept.ray_offsets.tolist() == [0, 7]
    assert torch.equal(kept.t_points, s.t_points[inside]) and torch.equal(kept.index, s.index[inside])
    again = render_samples(density, None, kept)
    assert torch.equal(again.weights, out.weights[inside]) and torch.equal(again.escaped, out.escaped)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fixed_sampler_without_the_outside_samples_is_the_full_sampler_filtered(dtype):
    """keep_outside=False generates only each ray's window of k around its chord through the box; the
    samples it keeps must be exactly the full N-sample layout's inside ones: rays from inside and from
    outside the box, rays that miss it, rays along an axis, grazing a face, leaving before sample N."""
    from radocc.ops import sample_fixed

    grid = VoxelGrid((-2.0, -2.0, -1.0), (2.0, 2.0, 1.0), (0.4, 0.4, 0.4))
    g = torch.Generator().manual_seed(3)
    o = torch.cat([torch.rand(300, 3, generator=g) * 3 - 1.5, torch.rand(300, 3, generator=g) * 16 - 8,
                   torch.tensor([[-5.0, 0.0, 0.0], [-5.0, 0.0, 1.0], [-5.0, 3.0, 0.0], [0.0, 0.0, 0.0]])]).to(dtype)
    d = torch.cat([torch.randn(600, 3, generator=g),
                   torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])]).to(dtype)
    d[::7, 2] = 0.0  # horizontal rays: a zero direction component
    zeros = torch.zeros(len(o), dtype=torch.long)
    rays = Rays(o, F.normalize(d, dim=-1), zeros, zeros)
    scale = (1 + torch.rand(len(o), generator=g)).to(dtype)
    full = sample_fixed(rays, grid, 0.17, 60, scale)
    inside = full.coef.abs().sum(1) > 0
    kept = sample_fixed(rays, grid, 0.17, 60, scale, keep_outside=False)
    assert 0 < inside.sum() < len(inside) and kept.num_samples == int(inside.sum())
    assert torch.equal(kept.ray_indices, full.ray_indices[inside]) and torch.equal(kept.t_points, full.t_points[inside])
    assert torch.equal(kept.index, full.index[inside]) and torch.equal(kept.coef, full.coef[inside])
    assert torch.equal(kept.ray_counts, torch.bincount(full.ray_indices[inside], minlength=len(o)))
