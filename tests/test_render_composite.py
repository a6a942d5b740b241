"""composite() against independent references: an mpmath per-ray product, the continuous
integral of a piecewise-constant medium, gradcheck, property tests and the stability sweep."""

from __future__ import annotations

import itertools
import math

import mpmath
import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from nerf_edu.render import composite, optical_depth, transmittance

# every test here runs on the fused kernels and on the torch reference (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("kernel_path")

mpmath.mp.dps = 30


def _mp_reference(sigma, color, deltas, background):
    """Per-ray loop in 30-digit arithmetic, written as the product form of T (not the code's
    cumsum) and weights T_i - T_{i+1}."""
    rgb, weights, trans = [], [], []
    for s_ray, c_ray, d_ray in zip(sigma, color, deltas, strict=True):
        T = mpmath.mpf(1)
        acc = [mpmath.mpf(0)] * len(c_ray[0])
        w_ray, t_ray = [], []
        for s, c, d in zip(s_ray, c_ray, d_ray, strict=True):
            T_next = T * mpmath.exp(-mpmath.mpf(s) * mpmath.mpf(d))
            w = T - T_next
            t_ray.append(T)
            w_ray.append(w)
            acc = [a + w * mpmath.mpf(ci) for a, ci in zip(acc, c, strict=True)]
            T = T_next
        acc = [a + T * mpmath.mpf(b) for a, b in zip(acc, background, strict=True)]
        rgb.append([float(a) for a in acc])
        weights.append([float(w) for w in w_ray])
        trans.append([float(t) for t in t_ray])
    return np.array(rgb), np.array(weights), np.array(trans)


def _random_medium(rng, rays, n, channels=3):
    # densities over many decades, with exact zeros (empty space) mixed in
    sigma = 10.0 ** rng.uniform(-4, 3, size=(rays, n)) * (rng.random((rays, n)) > 0.2)
    deltas = rng.uniform(0.0, 0.1, size=(rays, n))
    color = rng.random((rays, n, channels))
    return sigma, color, deltas


def test_matches_mpmath_reference_float64():
    rng = np.random.default_rng(1)
    sigma, color, deltas = _random_medium(rng, rays=24, n=32)
    background = [0.2, 0.5, 0.9]
    out = composite(*(torch.from_numpy(a) for a in (sigma, color, deltas)),
                    background=torch.tensor(background, dtype=torch.float64))
    rgb, weights, trans = _mp_reference(sigma, color, deltas, background)
    assert np.abs(out.rgb.numpy() - rgb).max() <= 1e-12
    assert np.abs(out.weights.numpy() - weights).max() <= 1e-12
    assert np.abs(out.transmittance.numpy() - trans).max() <= 1e-12
    assert np.abs(out.opacity.numpy() - weights.sum(-1)).max() <= 1e-12


def test_tiny_optical_depths_keep_relative_accuracy():
    # 1 - exp(-tau) would keep ~4 digits at tau = 1e-12; -expm1 keeps all of them
    sigma = torch.full((1, 8), 1e-12, dtype=torch.float64)
    out = composite(sigma, torch.ones(1, 8, 1, dtype=torch.float64), torch.ones(1, 8,
                    dtype=torch.float64))
    exact = [float(mpmath.exp(-mpmath.mpf(1e-12) * i) * -mpmath.expm1(-mpmath.mpf(1e-12)))
             for i in range(8)]
    assert np.max(np.abs(out.weights.numpy()[0] / exact - 1)) <= 1e-14
    assert abs(out.opacity.item() / float(-mpmath.expm1(-8 * mpmath.mpf(1e-12))) - 1) <= 1e-14


def _continuous_integral(edges, sigma, color, background):
    """C = ∫ T(t) σ(t) c(t) dt + T(L) c_bg for piecewise-constant σ, c, by 30-digit quadrature of
    the continuous equation (no use of the discrete formula)."""
    edges = [mpmath.mpf(e) for e in edges]

    def tau_of(t):  # ∫_0^t σ, exact for the piecewise-constant density
        total = mpmath.mpf(0)
        for i, s in enumerate(sigma):
            lo, hi = edges[i], edges[i + 1]
            if t <= lo:
                break
            total += mpmath.mpf(s) * (min(t, hi) - lo)
        return total

    out = []
    for ch in range(color.shape[1]):
        value = mpmath.mpf(0)
        for i in range(len(sigma)):  # integrate segment by segment (smooth inside each)
            f = lambda t, i=i, ch=ch: mpmath.exp(-tau_of(t)) * sigma[i] * color[i, ch]  # noqa: E731
            value += mpmath.quad(f, [edges[i], edges[i + 1]])
        value += mpmath.exp(-tau_of(edges[-1])) * background[ch]
        out.append(float(value))
    # the quadrature itself is checked: ∫ T σ dt over the ray is the opacity 1 - T(L), exactly
    absorbed = mpmath.fsum(mpmath.quad(lambda t, i=i: mpmath.exp(-tau_of(t)) * sigma[i],
                                       [edges[i], edges[i + 1]]) for i in range(len(sigma)))
    assert abs(absorbed - (1 - mpmath.exp(-tau_of(edges[-1])))) < mpmath.mpf(10) ** -25
    return np.array(out)


def test_exact_for_piecewise_constant_media():
    rng = np.random.default_rng(7)
    n = 6
    edges = np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 0.5, n))])
    sigma = rng.uniform(0.0, 8.0, n)
    sigma[2] = 0.0
    color = rng.random((n, 3))
    background = np.array([0.1, 0.6, 1.0])
    exact = _continuous_integral(edges, sigma, color, background)
    out = composite(torch.tensor(sigma), torch.tensor(color), torch.tensor(np.diff(edges)),
                    background=torch.tensor(background))
    assert np.abs(out.rgb.numpy() - exact).max() <= 1e-13


def test_batch_shapes_background_and_depth():
    g = torch.Generator().manual_seed(0)
    sigma = torch.rand(2, 5, 7, generator=g)
    color = torch.rand(2, 5, 7, 3, generator=g)
    deltas = torch.rand(7, generator=g)  # broadcast over rays
    t = torch.cumsum(deltas, 0).expand(2, 5, 7)
    out = composite(sigma, color, deltas, background=torch.ones(3), t=t)
    flat = composite(sigma.reshape(10, 7), color.reshape(10, 7, 3), deltas.expand(10, 7),
                     background=1.0, t=t.reshape(10, 7))
    assert out.rgb.shape == (2, 5, 3) and out.weights.shape == (2, 5, 7)
    assert out.opacity.shape == (2, 5) and out.depth.shape == (2, 5)
    torch.testing.assert_close(out.rgb.reshape(10, 3), flat.rgb)
    torch.testing.assert_close(out.depth, (out.weights * t).sum(-1))
    # no background = black background
    black = composite(sigma, color, deltas)
    torch.testing.assert_close(out.rgb - black.rgb, (1 - out.opacity)[..., None].expand(2, 5, 3))
    assert black.depth is None


@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
def test_rays_with_no_samples_see_the_background(dtype):
    """N = 0 samples per ray (e.g. every sample skipped as empty space): T_N = T_0 = 1, so the
    pixel is the background, opacity and depth 0, weights and transmittance empty."""
    sigma, deltas = torch.zeros(4, 0, dtype=dtype), torch.zeros(4, 0, dtype=dtype)
    color = torch.zeros(4, 0, 3, dtype=dtype)
    bg = torch.tensor([0.25, 0.5, 1.0])
    out = composite(sigma, color, deltas, background=bg, t=torch.zeros(4, 0, dtype=dtype))
    assert out.rgb.dtype == dtype and out.rgb.shape == (4, 3)
    assert torch.equal(out.rgb, bg.to(dtype).expand(4, 3))
    assert torch.equal(out.opacity, torch.zeros(4, dtype=dtype))
    assert torch.equal(out.depth, torch.zeros(4, dtype=dtype))
    assert out.weights.shape == (4, 0) and out.transmittance.shape == (4, 0)
    black = composite(sigma, color, deltas)
    assert torch.equal(black.rgb, torch.zeros(4, 3, dtype=dtype)) and black.depth is None
    assert transmittance(torch.zeros(2, 0, dtype=dtype)).tolist() == [[1.0], [1.0]]


def test_bad_input_fails_early_with_names():
    with pytest.raises(ValueError, match="'color'"):
        composite(torch.rand(4, 8), torch.rand(4, 7, 3), torch.rand(4, 8))
    with pytest.raises(ValueError, match="'deltas'"):
        composite(torch.rand(4, 8), torch.rand(4, 8, 3), torch.rand(4, 5))
    with pytest.raises(ValueError, match="floating point"):
        composite(torch.ones(4, 8, dtype=torch.int64), torch.rand(4, 8, 3), torch.rand(4, 8))
    with pytest.raises(ValueError, match="'t'"):
        composite(torch.rand(4, 8), torch.rand(4, 8, 3), torch.rand(4, 8), t=torch.rand(4, 3))


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(3)
    sigma = (torch.rand(3, 6, generator=g, dtype=torch.float64) * 4).requires_grad_()
    color = torch.rand(3, 6, 2, generator=g, dtype=torch.float64).requires_grad_()
    deltas = (torch.rand(3, 6, generator=g, dtype=torch.float64) * 0.5).requires_grad_()
    bg = torch.rand(2, generator=g, dtype=torch.float64).requires_grad_()
    t = torch.cumsum(deltas.detach(), -1).requires_grad_()

    def f(s, c, d, b, tt):
        out = composite(s, c, d, background=b, t=tt)
        return out.rgb, out.weights, out.opacity, out.depth

    assert torch.autograd.gradcheck(f, (sigma, color, deltas, bg, t))
    # and at sigma = 0 exactly, where NeRF must still be able to grow density
    zero = torch.zeros(1, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda s: composite(s, color[:1, :4].detach(), deltas[:1, :4].detach()).rgb, (zero,))


def test_gradient_at_zero_density_is_the_first_order_term():
    # dC/dσ_0 at σ = 0 for one segment in front of a background: δ (c_0 - c_bg)
    sigma = torch.zeros(1, dtype=torch.float64, requires_grad=True)
    out = composite(sigma, torch.tensor([[0.8]], dtype=torch.float64),
                    torch.tensor([0.25], dtype=torch.float64), background=0.2)
    out.rgb.sum().backward()
    assert sigma.grad.item() == pytest.approx(0.25 * (0.8 - 0.2), rel=1e-15)


densities = st.floats(0.0, 1e10, allow_nan=False, allow_infinity=False)
lengths = st.floats(0.0, 1e10, allow_nan=False, allow_infinity=False)


@given(st.lists(st.tuples(densities, lengths), min_size=1, max_size=24),
       st.sampled_from([torch.float32, torch.float64]))
def test_properties_of_weights_and_transmittance(samples, dtype):
    sigma = torch.tensor([s for s, _ in samples], dtype=dtype)
    deltas = torch.tensor([d for _, d in samples], dtype=dtype)
    color = torch.rand(len(samples), 3, dtype=dtype)
    out = composite(sigma, color, deltas, background=0.5)
    eps = torch.finfo(dtype).eps
    assert bool((out.weights >= 0).all())
    assert 0 <= out.opacity.item() <= 1
    assert abs(out.weights.sum().item() - out.opacity.item()) <= 4 * len(samples) * eps
    T = out.transmittance
    assert T[0].item() == 1.0 and bool((T.diff() <= 0).all())
    assert bool((out.rgb >= -eps).all()) and bool((out.rgb <= 1 + 4 * len(samples) * eps).all())


SWEEP_SIGMA = [0.0, 1e-30, 1e-8, 1.0, 1e3, 1e6, 1e10]
SWEEP_DELTA = [0.0, 1e-9, 1.0, 1e10]


def _values_and_grads(s, d, dtype, n=5):
    sigma = torch.full((2, n), s, dtype=torch.float64).to(dtype).requires_grad_()
    deltas = torch.full((2, n), d, dtype=torch.float64).to(dtype).requires_grad_()
    color = torch.linspace(0, 1, 2 * n * 3, dtype=torch.float64).reshape(2, n, 3).to(dtype)
    color.requires_grad_()
    t = torch.arange(n, dtype=dtype).expand(2, n)  # distances are not what is swept here
    out = composite(sigma, color, deltas, background=0.25, t=t)
    (out.rgb.sum() + out.opacity.sum() + out.depth.sum()).backward()
    return [out.rgb, out.weights, out.transmittance, out.opacity, sigma.grad, deltas.grad,
            color.grad]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_stability_sweep_values_and_gradients_finite(dtype):
    for s, d in itertools.product(SWEEP_SIGMA, SWEEP_DELTA):
        tensors = _values_and_grads(s, d, dtype)
        assert all(bool(torch.isfinite(x).all()) for x in tensors), (s, d, dtype)
        # and correct: compare with float64 closed form on a homogeneous ray
        if dtype == torch.float64:
            tau = mpmath.mpf(s) * mpmath.mpf(d)
            opacity = float(-mpmath.expm1(-5 * tau))
            assert tensors[3][0].item() == pytest.approx(opacity, rel=1e-14, abs=1e-300)


def test_stability_sweep_float16_reported_honestly():
    """float16 cannot hold 1e6 or 1e10 (max 65504) nor 1e-8 or 1e-9 (min subnormal 6e-8). The
    values stay finite (computed in float32), but some gradients are beyond float16's range:
    this test pins exactly which cells fail, so a change in either direction is noticed."""
    failing = set()
    for s, d in itertools.product(SWEEP_SIGMA, SWEEP_DELTA):
        tensors = _values_and_grads(s, d, torch.float16)
        assert all(bool(torch.isfinite(x).all()) for x in tensors[:4]), (s, d)
        if not all(bool(torch.isfinite(x).all()) for x in tensors[4:]):
            failing.add((s, d))
    # dC/dσ = δ·(…) with δ = 1e10 → inf; dC/dδ = σ·(…) with σ ≥ 1e6 → inf
    expected = {(s, 1e10) for s in (0.0, 1e-30, 1e-8)} | {(s, d) for s in (1e6, 1e10)
                                                          for d in (0.0, 1e-9)}
    assert failing == expected


def test_functions_behind_composite():
    tau = optical_depth(torch.tensor([0.0, 1e10], dtype=torch.float64),
                        torch.tensor([1e10, 1e10], dtype=torch.float64))
    assert tau.tolist() == [0.0, 1e20]
    T = transmittance(torch.tensor([[math.log(2), math.log(2)]], dtype=torch.float64))
    assert T[0].tolist() == pytest.approx([1.0, 0.5, 0.25], rel=1e-15)
