"""Packed compositing equals batched compositing (float64, ≤ 1e-12)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from nerf_edu.render.composite import composite
from nerf_edu.render.packed import (
    PackedSamples,
    composite_packed,
    pack_info,
    packed_transmittance,
)

# every test here runs on the fused kernels and on the torch reference (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("kernel_path")


def _random_packed(seed: int, n_rays: int = 7, max_count: int = 9):
    gen = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, max_count + 1, (n_rays,), generator=gen)
    counts[0] = 0  # a ray with no samples
    rays = torch.repeat_interleave(torch.arange(n_rays), counts)
    s = int(counts.sum())
    # densities over many decades, including zeros and an opaque sample
    sigma = 10.0 ** torch.empty(s, dtype=torch.float64).uniform_(-6, 4, generator=gen)
    sigma[torch.rand(s, generator=gen) < 0.2] = 0.0
    color = torch.rand(s, 3, dtype=torch.float64, generator=gen)
    deltas = torch.rand(s, dtype=torch.float64, generator=gen) * 0.1
    t_starts = torch.zeros(s, dtype=torch.float64)
    for r in range(n_rays):  # contiguous segments per ray, front to back
        sel = rays == r
        t_starts[sel] = 2.0 + torch.cumsum(deltas[sel], 0) - deltas[sel]
    return sigma, color, t_starts, t_starts + deltas, rays, n_rays


def _reference(sigma, color, t0, t1, rays, n_rays, background):
    """Independent per-ray loop with Python floats: T_i = exp(-Σ_{k<i} σ_k δ_k)."""
    rgb = torch.zeros(n_rays, 3, dtype=torch.float64)
    opacity = torch.zeros(n_rays, dtype=torch.float64)
    for r in range(n_rays):
        idx = torch.nonzero(rays == r).flatten().tolist()
        depth_sum, out = 0.0, [0.0, 0.0, 0.0]
        for i in idx:
            tau = float(sigma[i]) * float(t1[i] - t0[i])
            w = math.exp(-depth_sum) * -math.expm1(-tau)
            out = [o + w * float(c) for o, c in zip(out, color[i], strict=True)]
            depth_sum += tau
        residual = math.exp(-depth_sum)
        rgb[r] = torch.tensor([o + residual * background for o in out], dtype=torch.float64)
        opacity[r] = -math.expm1(-depth_sum)
    return rgb, opacity


@pytest.mark.parametrize("seed", range(5))
def test_packed_equals_batched_and_reference(seed):
    sigma, color, t0, t1, rays, n_rays = _random_packed(seed)
    out = composite_packed(sigma, color, t0, t1, rays, n_rays, background=0.5)
    ref_rgb, ref_opacity = _reference(sigma, color, t0, t1, rays, n_rays, 0.5)
    torch.testing.assert_close(out.rgb, ref_rgb, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.opacity, ref_opacity, rtol=0, atol=1e-12)
    for r in range(1, n_rays):  # the batched composite on each ray's own samples
        sel = rays == r
        if not bool(sel.any()):
            continue
        batched = composite(sigma[sel], color[sel], (t1 - t0)[sel], background=0.5,
                            t=0.5 * (t0 + t1)[sel])
        torch.testing.assert_close(out.rgb[r], batched.rgb, rtol=0, atol=1e-12)
        torch.testing.assert_close(out.weights[sel], batched.weights, rtol=0, atol=1e-12)
        torch.testing.assert_close(out.transmittance[sel], batched.transmittance, rtol=0,
                                   atol=1e-12)
        torch.testing.assert_close(out.depth[r], batched.depth, rtol=0, atol=1e-12)
    assert out.rgb[0].tolist() == [0.5, 0.5, 0.5] and out.opacity[0] == 0


def test_equal_counts_equal_one_batched_call_and_gradients():
    gen = torch.Generator().manual_seed(9)
    sigma = torch.rand(4, 6, dtype=torch.float64, generator=gen) * 5
    color = torch.rand(4, 6, 3, dtype=torch.float64, generator=gen)
    deltas = torch.rand(4, 6, dtype=torch.float64, generator=gen)
    t0 = torch.cumsum(deltas, -1) - deltas
    rays = torch.arange(4).repeat_interleave(6)
    s1, c1 = sigma.clone().requires_grad_(), color.clone().requires_grad_()
    s2 = sigma.reshape(-1).clone().requires_grad_()
    c2 = color.reshape(-1, 3).clone().requires_grad_()
    batched = composite(s1, c1, deltas, background=1.0)
    packed = composite_packed(s2, c2, t0.reshape(-1), (t0 + deltas).reshape(-1), rays, 4, 1.0)
    torch.testing.assert_close(packed.rgb, batched.rgb, rtol=0, atol=1e-12)
    upstream = torch.rand(4, 3, dtype=torch.float64, generator=gen)
    (batched.rgb * upstream).sum().backward()
    (packed.rgb * upstream).sum().backward()
    torch.testing.assert_close(s2.grad.reshape(4, 6), s1.grad, rtol=0, atol=1e-12)
    torch.testing.assert_close(c2.grad.reshape(4, 6, 3), c1.grad, rtol=0, atol=1e-12)


def test_gradcheck():
    sigma, color, t0, t1, rays, n_rays = _random_packed(3, n_rays=3, max_count=4)
    sigma = sigma.clamp(max=10).requires_grad_()
    color = color.requires_grad_()
    assert torch.autograd.gradcheck(
        lambda s, c: composite_packed(s, c, t0, t1, rays, n_rays, 0.2).rgb, (sigma, color))


@given(st.integers(0, 2**20))
def test_properties(kernel_path, seed):
    sigma, color, t0, t1, rays, n_rays = _random_packed(seed)
    out = composite_packed(sigma, color, t0, t1, rays, n_rays)
    assert bool((out.weights >= 0).all())
    sums = torch.zeros(n_rays, dtype=torch.float64).index_add_(0, rays, out.weights)
    torch.testing.assert_close(sums, out.opacity, rtol=0, atol=1e-12)
    assert bool((out.opacity <= 1).all())
    trans = packed_transmittance(sigma, t1 - t0, rays, n_rays)
    # the reference path computes T exactly as packed_transmittance does; the fused kernel sums
    # the optical depths in its own loop and takes its own exp: T = exp(-τ) with τ a few ulp
    # apart, i.e. a relative difference of a few ulp times (1 + τ)
    if kernel_path == "reference":
        torch.testing.assert_close(trans, out.transmittance, rtol=0, atol=0)
    else:
        tau, diff = -torch.log(trans), (out.transmittance - trans).abs()
        assert bool(((diff == 0) | (diff <= 8e-16 * (1 + tau) * trans)).all())
    info = pack_info(rays, n_rays)
    later = info.position > 0
    assert bool((trans[later] <= trans[torch.nonzero(later).flatten() - 1]).all())


def test_packed_samples_helpers_and_bad_input():
    samples = PackedSamples(torch.tensor([0.0, 1.0, 0.0]), torch.tensor([1.0, 1.5, 2.0]),
                            torch.tensor([0, 0, 2]), 3)
    assert samples.deltas.tolist() == [1.0, 0.5, 2.0]
    assert samples.samples_per_ray().tolist() == [2, 0, 1]
    assert samples.select(torch.tensor([True, False, True])).ray_indices.tolist() == [0, 2]
    with pytest.raises(ValueError, match="sorted"):
        pack_info(torch.tensor([1, 0]), 2)
    with pytest.raises(ValueError, match="samples"):
        composite_packed(torch.ones(2), torch.ones(3, 3), torch.zeros(2), torch.ones(2),
                         torch.tensor([0, 0]), 1)
