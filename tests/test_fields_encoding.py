"""FrequencyEncoding and SHEncoding against hand-computed values, scipy's complex harmonics and
quadrature on the sphere."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy.special import roots_legendre, sph_harm_y

from nerf_edu.fields import FrequencyEncoding, IdentityEncoding, SHEncoding, make_encoding


# ------------------------------------------------------------------ frequency encoding
@pytest.mark.parametrize("L", [0, 1, 4, 10])
@pytest.mark.parametrize("in_dim", [1, 2, 3, 5])
@pytest.mark.parametrize("include_input", [True, False])
@pytest.mark.parametrize("variant", ["nerf", "seed"])
def test_frequency_out_dim(L, in_dim, include_input, variant):
    if L == 0 and not include_input:
        with pytest.raises(ValueError, match="encodes nothing"):
            FrequencyEncoding(L, include_input, variant=variant, in_dim=in_dim)
        return
    enc = FrequencyEncoding(L, include_input, variant=variant, in_dim=in_dim)
    per_coordinate = 2 * L if variant == "nerf" else 4 * L  # the seed: 2L frequencies, in pairs
    assert enc.out_dim == in_dim * (int(include_input) + per_coordinate)
    out = enc(torch.rand(4, 3, in_dim))
    assert out.shape == (4, 3, enc.out_dim)


def test_paper_values_by_hand():
    # p = 0.25, s = π: sin(π/4), cos(π/4), sin(π/2), cos(π/2), sin(π), cos(π)
    out = FrequencyEncoding(3, in_dim=1)(torch.tensor([0.25], dtype=torch.float64))
    r = math.sqrt(0.5)
    expected = [0.25, r, r, 1.0, 0.0, 0.0, -1.0]
    torch.testing.assert_close(out, torch.tensor(expected, dtype=torch.float64), atol=1e-15, rtol=0)


def test_layout_blocks_of_coordinates():
    # NeRF's layout: [p, sin(f0 p), cos(f0 p), sin(f1 p), ...], each a block over (x, y).
    p = torch.tensor([0.5, -0.25], dtype=torch.float64)
    out = FrequencyEncoding(2, in_dim=2)(p)
    pi = math.pi
    expected = [0.5, -0.25,
                math.sin(pi * 0.5), math.sin(-pi * 0.25), math.cos(pi * 0.5), math.cos(-pi * 0.25),
                math.sin(2 * pi * 0.5), math.sin(-2 * pi * 0.25),
                math.cos(2 * pi * 0.5), math.cos(-2 * pi * 0.25)]
    torch.testing.assert_close(out, torch.tensor(expected, dtype=torch.float64), atol=1e-15, rtol=0)


def test_official_code_scale_one():
    p = torch.tensor([0.3], dtype=torch.float64)
    out = FrequencyEncoding(2, include_input=False, scale=1.0, in_dim=1)(p)
    expected = [math.sin(0.3), math.cos(0.3), math.sin(0.6), math.cos(0.6)]
    torch.testing.assert_close(out, torch.tensor(expected, dtype=torch.float64), atol=1e-15, rtol=0)


def test_seed_variant_values():
    # the lecture's γ(p) = (sin(2^0 p), cos(2^0 p), ..., sin(2^{2L-1} p), cos(2^{2L-1} p)):
    # sine and cosine in pairs at each frequency 2^k, k = 0..2L-1, no π: 4L numbers
    p = torch.tensor([0.5], dtype=torch.float64)
    enc = FrequencyEncoding(2, variant="seed", in_dim=1)
    assert enc.scale == 1.0 and enc.out_dim == 1 + 4 * 2
    expected = [0.5] + [f(2.0**k * 0.5) for k in range(4) for f in (math.sin, math.cos)]
    torch.testing.assert_close(enc(p), torch.tensor(expected, dtype=torch.float64), atol=1e-15,
                               rtol=0)
    assert float(FrequencyEncoding(10, variant="seed").frequencies.max()) == 2.0**19


def test_highest_frequency_of_each_variant():
    L = 10
    assert float(FrequencyEncoding(L).frequencies.max()) == pytest.approx(2**9 * math.pi)
    assert float(FrequencyEncoding(L, scale=1.0).frequencies.max()) == 2**9
    assert float(FrequencyEncoding(L, variant="seed").frequencies.max()) == 2 ** (2 * L - 1)


@pytest.mark.parametrize("dtype", [torch.float16, torch.float32, torch.float64])
def test_dtypes_finite_and_preserved(dtype):
    p = (torch.rand(100, 3, dtype=torch.float64) * 200 - 100).to(dtype)
    for enc in (FrequencyEncoding(10), FrequencyEncoding(10, variant="seed"), SHEncoding(4)):
        x = torch.nn.functional.normalize(p.double(), dim=-1).to(dtype) if isinstance(
            enc, SHEncoding) else p
        out = enc(x)
        assert out.dtype == dtype
        assert torch.isfinite(out).all()


def test_float32_matches_float64_for_paper_frequencies():
    p = torch.rand(1000, 3, dtype=torch.float64) * 2 - 1
    enc = FrequencyEncoding(10)
    err = (enc(p.float()).double() - enc(p)).abs().max()
    # 2^9 π |p| ≤ 1609 rad: float32's relative rounding of the argument gives ≈ 1609 · 6e-8
    assert err < 2e-4


def test_gradient_matches_derivative():
    p = torch.tensor([0.1, 0.7], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(FrequencyEncoding(3, in_dim=2), (p,))


@given(st.lists(st.floats(-10, 10), min_size=1, max_size=6), st.integers(0, 8))
def test_entries_bounded_property(values, L):
    p = torch.tensor(values, dtype=torch.float64)[:, None]
    out = FrequencyEncoding(L, include_input=False, in_dim=1)(p) if L else p
    if L:
        assert (out.abs() <= 1.0).all()
        # sin² + cos² = 1 for every octave of the paper's variant
        pairs = out.reshape(len(values), L, 2)
        torch.testing.assert_close((pairs**2).sum(-1), torch.ones(len(values), L,
                                   dtype=torch.float64))


def test_bad_arguments():
    with pytest.raises(ValueError, match="variant"):
        FrequencyEncoding(4, variant="tancik")
    with pytest.raises(ValueError, match="L"):
        FrequencyEncoding(-1)
    with pytest.raises(ValueError, match="scale"):
        FrequencyEncoding(4, scale=0.0)
    with pytest.raises(ValueError, match=r"in_dim=2"):
        FrequencyEncoding(4)(torch.zeros(5, 2))
    with pytest.raises(ValueError, match="degree"):
        SHEncoding(5)
    with pytest.raises(ValueError, match="otype"):
        make_encoding({"otype": "HashGridX"})
    with pytest.raises(ValueError, match="unknown field"):
        make_encoding({"otype": "Frequency", "n_levels": 4})


def test_configs_roundtrip_through_json():
    for enc in (FrequencyEncoding(6, include_input=False, scale=1.0), FrequencyEncoding(3,
                variant="seed"), SHEncoding(3), IdentityEncoding(3)):
        rebuilt = make_encoding(json.loads(json.dumps(enc.config)))
        assert type(rebuilt) is type(enc) and rebuilt.config == enc.config
        x = torch.nn.functional.normalize(torch.randn(7, 3), dim=-1)
        torch.testing.assert_close(rebuilt(x), enc(x))
    assert make_encoding(None, in_dim=2).out_dim == 2


# ------------------------------------------------------------------ spherical harmonics
def _real_sh_scipy(l: int, m: int, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Real SH from scipy's complex orthonormal ones (with Condon–Shortley phase)."""
    y = sph_harm_y(l, abs(m), theta, phi)
    if m > 0:
        return math.sqrt(2) * y.real
    if m < 0:
        return math.sqrt(2) * y.imag
    return y.real


def _unit(n, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_sh_against_scipy():
    d = _unit(500)
    theta, phi = np.arccos(np.clip(d[:, 2], -1, 1)), np.arctan2(d[:, 1], d[:, 0])
    ours = SHEncoding(4)(torch.from_numpy(d)).numpy()
    col = 0
    for l in range(4):
        for m in range(-l, l + 1):
            np.testing.assert_allclose(ours[:, col], _real_sh_scipy(l, m, theta, phi), atol=1e-13,
                                       err_msg=f"Y_{l},{m}")
            col += 1
    assert col == 16


def test_sh_orthonormal_by_quadrature():
    # Gauss–Legendre in cos θ (exact to degree 2·12−1) × 16 equispaced φ (exact to frequency 15):
    # exact for products of harmonics of degree ≤ 3.
    mu, w_mu = roots_legendre(12)
    phi = np.arange(16) * 2 * np.pi / 16
    MU, PHI = np.meshgrid(mu, phi, indexing="ij")
    s = np.sqrt(1 - MU**2)
    d = np.stack([s * np.cos(PHI), s * np.sin(PHI), MU], axis=-1).reshape(-1, 3)
    w = (w_mu[:, None] * np.full(16, 2 * np.pi / 16)[None, :]).reshape(-1)
    Y = SHEncoding(4)(torch.from_numpy(d)).numpy()
    gram = (Y * w[:, None]).T @ Y
    np.testing.assert_allclose(gram, np.eye(16), atol=1e-13)


@pytest.mark.parametrize("degree", [1, 2, 3, 4])
def test_sh_degree_prefix(degree):
    d = torch.from_numpy(_unit(20, seed=degree))
    out = SHEncoding(degree)(d)
    assert out.shape == (20, degree**2)
    torch.testing.assert_close(out, SHEncoding(4)(d)[:, : degree**2])


# ------------------------------------------------------------------ spectral bias (Chapter 3)
def test_encoding_beats_raw_coordinates_on_a_short_fit():
    from nerf_edu.bench.encoding import fit, signal_1d, torch_threads

    signal = signal_1d(256)
    with torch_threads(1):
        raw = fit(signal, "none", 0, steps=150, eval_every=150).records[-1]
        enc = fit(signal, "paper", 6, steps=150, eval_every=150).records[-1]
    assert enc["psnr_train"] > raw["psnr_train"] + 10, (raw, enc)
    assert enc["psnr"] > raw["psnr"] + 5, (raw, enc)


def test_nyquist_level_by_hand():
    from nerf_edu.bench.encoding import nyquist_level

    # Δ = 1/64: π/Δ = 64π.  paper: 2^(L-1)π <= 64π -> L <= 7; official: 2^(L-1) <= 201 -> L <= 8;
    # seed: 2^(2L-1) <= 201 -> L <= 4
    levels = range(1, 12)
    assert nyquist_level(1 / 64, "paper", levels) == 7
    assert nyquist_level(1 / 64, "official", levels) == 8
    assert nyquist_level(1 / 64, "seed", levels) == 4


def test_procedural_image_range_and_detail():
    from nerf_edu.bench.encoding import image_signal

    sig = image_signal(64)
    assert sig.values.shape == (64, 64, 3) and sig.coords.shape == (64, 64, 2)
    assert float(sig.values.min()) >= 0 and float(sig.values.max()) <= 1
    assert int(sig.train.sum()) == 32 * 32
    # fine detail: neighbouring pixels differ by more than 0.2 somewhere
    assert float(sig.values.diff(dim=1).abs().max()) > 0.2


@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)), min_size=1,
                max_size=20))
def test_sh_addition_theorem_property(vectors):
    # Unsöld / addition theorem: sum_m Y_{l,m}(d)^2 = (2l + 1) / (4π) for every unit d.
    d = torch.tensor(vectors, dtype=torch.float64)
    norms = d.norm(dim=-1, keepdim=True)
    d = torch.where(norms > 1e-6, d / norms.clamp_min(1e-6), torch.tensor([0.0, 0.0, 1.0],
                                                                          dtype=torch.float64))
    Y = SHEncoding(4)(d)
    start = 0
    for l in range(4):
        band = Y[:, start : start + 2 * l + 1]
        torch.testing.assert_close((band**2).sum(-1), torch.full((len(d),), (2 * l + 1) / (4 *
                                   math.pi), dtype=torch.float64), rtol=1e-12, atol=1e-12)
        start += 2 * l + 1
