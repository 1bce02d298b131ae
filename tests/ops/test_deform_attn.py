"""Deformable attention against a naive loop over the sampling points (float64), and gradcheck."""
import torch

from radocc.ops.deform_attn import MultiScaleDeformableAttention, multi_scale_deformable_attention


def _naive(value, shapes, loc, attn):
    """Explicit bilinear interpolation at pixel coordinates (x W - 0.5, y H - 0.5), zeros outside."""
    b, s, m, d = value.shape
    _, q, _, L, p, _ = loc.shape
    out = torch.zeros(b, q, m, d, dtype=value.dtype)
    starts = [0]
    for h, w in shapes:
        starts.append(starts[-1] + h * w)
    for bi in range(b):
        for qi in range(q):
            for mi in range(m):
                for li, (h, w) in enumerate(shapes):
                    fmap = value[bi, starts[li]:starts[li + 1], mi].view(h, w, d)
                    for pi in range(p):
                        x = loc[bi, qi, mi, li, pi, 0] * w - 0.5
                        y = loc[bi, qi, mi, li, pi, 1] * h - 0.5
                        x0, y0 = int(torch.floor(x)), int(torch.floor(y))
                        acc = torch.zeros(d, dtype=value.dtype)
                        for dx in (0, 1):
                            for dy in (0, 1):
                                xi, yi = x0 + dx, y0 + dy
                                wgt = (1 - abs(x - xi)) * (1 - abs(y - yi))
                                if 0 <= xi < w and 0 <= yi < h:
                                    acc = acc + wgt * fmap[yi, xi]
                        out[bi, qi, mi] += attn[bi, qi, mi, li, pi] * acc
    return out.reshape(b, q, m * d)


def _case(seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    shapes = [(3, 5), (2, 3)]
    b, q, m, d, p = 2, 4, 2, 3, 3
    s = sum(h * w for h, w in shapes)
    value = torch.randn(b, s, m, d, generator=g, dtype=dtype)
    loc = torch.rand(b, q, m, len(shapes), p, 2, generator=g, dtype=dtype) * 1.4 - 0.2  # some outside the maps
    attn = torch.rand(b, q, m, len(shapes), p, generator=g, dtype=dtype)
    return value, shapes, loc, attn


def test_equals_a_naive_loop_including_locations_outside_the_maps():
    value, shapes, loc, attn = _case()
    assert ((loc < 0) | (loc > 1)).any()
    got = multi_scale_deformable_attention(value, shapes, loc, attn)
    assert torch.allclose(got, _naive(value, shapes, loc, attn), atol=1e-12)


def test_a_location_at_a_pixel_centre_reads_that_pixel():
    value = torch.arange(12, dtype=torch.float64).view(1, 12, 1, 1)  # one 3 x 4 map, one channel
    loc = torch.tensor([(2 + 0.5) / 4, (1 + 0.5) / 3], dtype=torch.float64).view(1, 1, 1, 1, 1, 2)
    out = multi_scale_deformable_attention(value, [(3, 4)], loc, torch.ones(1, 1, 1, 1, 1, dtype=torch.float64))
    assert float(out) == 1 * 4 + 2  # row 1, column 2


def test_gradcheck_float64():
    value, shapes, loc, attn = _case(seed=1)
    loc = loc.clamp(0.05, 0.95)  # inside the maps (random points miss the kinks at pixel centres)
    for t in (value, loc, attn):
        t.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v, l, a: multi_scale_deformable_attention(v, shapes, l, a),
                                    (value, loc, attn), eps=1e-6, atol=1e-5)


def test_layer_starts_with_uniform_weights_and_masks_queries():
    torch.manual_seed(0)
    layer = MultiScaleDeformableAttention(8, heads=2, levels=1, points=4).double()
    query = torch.randn(1, 5, 8, dtype=torch.float64)
    value = torch.randn(1, 12, 8, dtype=torch.float64)
    ref = torch.rand(1, 5, 2, 2, dtype=torch.float64)
    mask = torch.tensor([[1, 0, 1, 1, 0]])
    out = layer(query, value, [(3, 4)], ref, key_mask=mask)
    assert out.shape == (1, 5, 8) and (out[0, 1] == 0).all() and (out[0, 4] == 0).all()
    # the same reference points and a zero offset head read the same features: offsets only come from the bias
    attn = layer.attention_weights(query).view(1, 5, 2, 4).softmax(-1)
    assert torch.allclose(attn, torch.full_like(attn, 0.25))
