"""sample_pdf draws from its piecewise-constant pdf: KS and χ² tests with fixed seeds (and proof
that the tests catch a wrong sampler), exact quantiles, fall-backs, and property tests."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats

from nerf_edu.render.hierarchical import pdf_cdf, sample_pdf

P_THRESHOLD = 1e-3  # a correct sampler fails with probability 1e-3 per test (fixed seed: never)


def _ray(seed=0, m=32):
    """Uneven bins on [2, 6] and spiky weights with zeros, as a coarse pass produces."""
    rng = np.random.default_rng(seed)
    widths = rng.uniform(0.2, 1.0, size=m)
    bins = 2.0 + 4.0 * np.concatenate([[0.0], np.cumsum(widths)]) / widths.sum()
    weights = rng.gamma(0.5, size=m)
    weights[rng.choice(m, size=m // 4, replace=False)] = 0.0
    return bins, weights


def _reference_cdf(bins, weights):
    """The piecewise-linear CDF, computed independently in float64 numpy."""
    cdf = np.concatenate([[0.0], np.cumsum(weights)]) / weights.sum()
    return lambda x: np.interp(x, bins, cdf)


def _draw(bins, weights, n, seed=0, shift=0.0):
    g = torch.Generator().manual_seed(seed)
    t = sample_pdf(torch.from_numpy(bins), torch.from_numpy(weights), n, generator=g).numpy()
    return t + shift * (bins[1:] - bins[:-1]).mean()


def _chi2_p(t, bins, weights):
    counts, _ = np.histogram(t, bins=bins)
    keep = weights > 0
    assert counts[~keep].sum() == 0, "samples landed in zero-weight bins"
    expected = len(t) * weights[keep] / weights.sum()
    return stats.chisquare(counts[keep], expected).pvalue


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ks_against_piecewise_linear_cdf(seed):
    bins, weights = _ray(seed)
    t = _draw(bins, weights, 20000, seed=seed)
    ks = stats.kstest(t, _reference_cdf(bins, weights))
    assert ks.pvalue > P_THRESHOLD, ks
    # The same test rejects a sampler that is off by a fifth of a bin ...
    wrong = stats.kstest(_draw(bins, weights, 20000, seed=seed, shift=0.2),
                         _reference_cdf(bins, weights))
    assert wrong.pvalue < 1e-6, wrong
    # ... and one that samples bin centres' neighbours (weights rolled by one bin)
    rolled = _draw(bins, np.roll(weights, 1), 20000, seed=seed)
    assert stats.kstest(rolled, _reference_cdf(bins, weights)).pvalue < 1e-6


@pytest.mark.parametrize("seed", [0, 3])
def test_chi2_on_bins(seed):
    bins, weights = _ray(seed)
    t = _draw(bins, weights, 20000, seed=seed)
    assert _chi2_p(t, bins, weights) > P_THRESHOLD
    # a sampler that ignores the weights within the support (uniform in each bin's index) fails
    uniform = _draw(bins, (weights > 0).astype(float), 20000, seed=seed)
    assert _chi2_p(uniform, bins, weights) < 1e-6


def test_uniform_within_a_bin():
    # One bin with all the mass: the samples are uniform on it (KS against the uniform CDF).
    bins = np.array([0.0, 1.0, 3.0, 4.0])
    t = _draw(bins, np.array([0.0, 1.0, 0.0]), 5000, seed=7)
    assert ((t >= 1) & (t <= 3)).all()
    assert stats.kstest(t, stats.uniform(loc=1, scale=2).cdf).pvalue > P_THRESHOLD


def test_deterministic_gives_midpoint_quantiles_exactly():
    rng = np.random.default_rng(5)
    bins = np.sort(rng.uniform(0, 10, size=17))
    weights = rng.uniform(0.1, 2.0, size=16)  # all positive: the inverse CDF is single-valued
    n = 50
    u = (np.arange(n) + 0.5) / n
    cdf = np.concatenate([[0.0], np.cumsum(weights)]) / weights.sum()
    expected = np.interp(u, cdf, bins)  # inverse of a strictly increasing piecewise-linear map
    t = sample_pdf(torch.from_numpy(bins), torch.from_numpy(weights), n, deterministic=True)
    np.testing.assert_allclose(t.numpy(), expected, rtol=0, atol=1e-12)


def test_zero_weights_fall_back_to_uniform():
    bins = torch.linspace(1.0, 5.0, 9, dtype=torch.float64).expand(3, 9)
    t = sample_pdf(bins, torch.zeros(3, 8, dtype=torch.float64), 4, deterministic=True)
    torch.testing.assert_close(t, torch.tensor([1.5, 2.5, 3.5, 4.5], dtype=torch.float64)
                               .expand(3, 4))
    g = torch.Generator().manual_seed(0)
    r = sample_pdf(bins[0], torch.zeros(8, dtype=torch.float64), 5000, generator=g)
    assert stats.kstest(r.numpy(), stats.uniform(loc=1, scale=4).cdf).pvalue > P_THRESHOLD


def test_mixed_rows_zero_and_nonzero():
    bins = torch.linspace(0.0, 1.0, 5).expand(2, 5)
    weights = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
    t = sample_pdf(bins, weights, 2, deterministic=True)
    torch.testing.assert_close(t, torch.tensor([[0.25, 0.75], [0.8125, 0.9375]]))


def test_never_nan_float16_huge_and_bad_weights():
    bins = torch.linspace(2.0, 6.0, 65, dtype=torch.float16).expand(4, 65)
    weights = torch.stack([
        torch.full((64,), 6e4, dtype=torch.float16),                  # sum overflows float16
        torch.full((64,), 1e-7, dtype=torch.float16),                 # subnormal
        torch.tensor([float("inf")] + [1.0] * 63, dtype=torch.float16),
        torch.tensor([float("nan"), -1.0] + [0.0] * 62, dtype=torch.float16),
    ])
    for deterministic in (True, False):
        t = sample_pdf(bins, weights, 32, deterministic=deterministic)
        assert t.dtype == torch.float16 and torch.isfinite(t).all()
        assert (t.diff(dim=-1) >= 0).all() and (t >= 2).all() and (t <= 6).all()
    huge = torch.full((1, 64), 3e38)  # float32: the sum of the weights overflows
    assert torch.isfinite(sample_pdf(bins[:1].float(), huge, 16)).all()
    # nan and -1 count as 0, so row 3 falls back to uniform
    t = sample_pdf(bins[3], weights[3], 4, deterministic=True)
    torch.testing.assert_close(t, torch.tensor([2.5, 3.5, 4.5, 5.5], dtype=torch.float16))


def test_no_gradient_into_weights_or_bins():
    bins = torch.linspace(0, 1, 9, requires_grad=True)
    weights = torch.rand(8, requires_grad=True)
    t = sample_pdf(bins, weights, 16)
    assert not t.requires_grad


def test_generator_reproducible_and_broadcast():
    bins = torch.linspace(0, 1, 9)
    weights = torch.rand(5, 8)
    a = sample_pdf(bins, weights, 7, generator=torch.Generator().manual_seed(3))
    b = sample_pdf(bins, weights, 7, generator=torch.Generator().manual_seed(3))
    assert a.shape == (5, 7)
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_cdf():
    cdf = pdf_cdf(torch.tensor([[1.0, 1.0, 2.0], [0.0, 0.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(cdf, torch.tensor([[0, 0.25, 0.5, 1.0], [0, 1 / 3, 2 / 3, 1.0]],
                                                 dtype=torch.float64))


def test_bad_input():
    with pytest.raises(ValueError, match="bins must be"):
        sample_pdf(torch.zeros(8), torch.zeros(8), 4)
    with pytest.raises(ValueError, match="n must be"):
        sample_pdf(torch.zeros(9), torch.zeros(8), 0)


@given(
    widths=st.lists(st.floats(0.0, 10.0), min_size=1, max_size=20),
    data=st.data(),
    n=st.integers(1, 40),
    dtype=st.sampled_from([torch.float16, torch.float32, torch.float64]),
    deterministic=st.booleans(),
    seed=st.integers(0, 2**31 - 1),
)
def test_properties(widths, data, n, dtype, deterministic, seed):
    m = len(widths)
    weights = data.draw(st.lists(st.one_of(st.just(0.0), st.floats(0.0, 1e30)), min_size=m,
                                 max_size=m))
    start = data.draw(st.floats(-100.0, 100.0))
    bins = torch.tensor([start] + list(start + np.cumsum(widths)), dtype=torch.float64).to(dtype)
    w = torch.tensor(weights, dtype=torch.float64).to(dtype)
    w = torch.nan_to_num(w, posinf=torch.finfo(dtype).max)
    t = sample_pdf(bins, w, n, deterministic=deterministic,
                   generator=torch.Generator().manual_seed(seed))
    assert t.shape == (n,) and t.dtype == dtype
    assert torch.isfinite(t).all()
    assert (t >= bins[0]).all() and (t <= bins[-1]).all()
    assert (t.diff() >= 0).all()
    # no sample in a bin of zero weight unless every weight is zero (the uniform fall-back)
    if (w > 0).any():
        idx = torch.searchsorted(bins.double(), t.double(), right=True) - 1
        idx = idx.clamp(0, m - 1)
        inside = (t.double() > bins.double()[idx]) & (t.double() < bins.double()[idx + 1])
        assert (w[idx][inside] > 0).all()


def test_float32_quantile_that_rounds_to_one_stays_in_the_support():
    """In float32 the sorted uniforms S_k / S_{n+1} round to exactly 1.0 for about 4e-3 of the
    rays at n = 20 000. Such a u used to be placed at bins[M-1], the left edge of the last bin,
    even when the last bins carry no weight: outside the support of the pdf."""
    gen = torch.Generator().manual_seed(0)
    rays, m, n, empty = 2048, 32, 20_000, 6
    bins = torch.linspace(2.0, 6.0, m + 1).expand(rays, m + 1)
    weights = torch.rand(rays, m, generator=gen) + 0.1
    weights[:, -empty:] = 0.0  # the pdf's support ends at bins[m - empty]
    t = sample_pdf(bins, weights, n, generator=gen)
    end = bins[:, m - empty]
    assert bool((t <= end[:, None]).all()), int((t > end[:, None]).any(-1).sum())
