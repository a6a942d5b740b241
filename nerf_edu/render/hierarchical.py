"""Hierarchical (coarse-to-fine) sampling: inverse-CDF sampling of the coarse weights.

NeRF {cite}`mildenhall2020nerf` (its eq. 5) renders a ray once with N_c stratified samples,
normalises the compositing weights :math:`\\hat w_i = w_i / \\sum_j w_j` into a piecewise-constant
pdf along the ray, and draws N_f more samples from it, so that the fine network is evaluated where
the coarse one saw matter.

>>> bins = torch.tensor([0.0, 1.0, 2.0])
>>> sample_pdf(bins, torch.tensor([1.0, 3.0]), 4, deterministic=True)
tensor([0.5000, 1.1667, 1.5000, 1.8333])
"""

from __future__ import annotations

import torch

__all__ = ["pdf_cdf", "sample_pdf"]


def pdf_cdf(weights: torch.Tensor) -> torch.Tensor:
    r"""The CDF at the bin edges of the piecewise-constant pdf :math:`\hat w_i = w_i/\sum_j w_j`:

    .. math:: F_0 = 0,\qquad F_i = \sum_{k < i} \hat w_k,\qquad F_M = 1 .

    weights: (..., M), non-negative → cdf: (..., M+1) in float32 (float64 for float64 input).
    Negative and NaN weights count as 0, +inf as the dtype's largest value; rows whose weights
    are all zero get the uniform pdf :math:`\hat w_i = 1/M` — so the CDF is always finite,
    non-decreasing, and ends exactly at 1. Weights are scaled by their row maximum before
    summing, so float16/32 weights near their overflow limit do not overflow the sum.

    >>> pdf_cdf(torch.tensor([1.0, 0.0, 3.0]))
    tensor([0.0000, 0.2500, 0.2500, 1.0000])
    >>> pdf_cdf(torch.zeros(4))
    tensor([0.0000, 0.2500, 0.5000, 0.7500, 1.0000])
    """
    if weights.ndim < 1 or weights.shape[-1] < 1:
        raise ValueError(f"pdf_cdf: weights must have shape (..., M) with M >= 1, got "
                         f"{tuple(weights.shape)}")
    work = torch.float64 if weights.dtype == torch.float64 else torch.float32
    w = weights.detach().to(work)
    w = torch.nan_to_num(w, nan=0.0, posinf=torch.finfo(work).max, neginf=0.0).clamp_min(0.0)
    peak = w.amax(dim=-1, keepdim=True)
    empty = peak <= 0
    w = torch.where(empty, torch.ones_like(w), w / torch.where(empty, torch.ones_like(peak), peak))
    cdf = torch.cumsum(w, dim=-1)
    cdf = cdf / cdf[..., -1:]
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf[..., :-1], torch.ones_like(cdf[..., :1])],
                    dim=-1)
    return cdf


def sample_pdf(
    bins: torch.Tensor,
    weights: torch.Tensor,
    n: int,
    deterministic: bool = False,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    r"""Draw n samples per ray from the piecewise-constant pdf with mass :math:`\hat w_i` spread
    uniformly over :math:`[b_i, b_{i+1})`, by inverting its piecewise-linear CDF:

    .. math::
        t = b_i + \frac{u - F_i}{F_{i+1} - F_i}\,(b_{i+1} - b_i),
        \qquad F_i \le u < F_{i+1},

    with :math:`F` from :func:`pdf_cdf`. Random mode: :math:`u` i.i.d. uniform on [0, 1], drawn
    already sorted (so the samples come out sorted). Deterministic mode: the midpoint quantiles
    :math:`u_j = (j + \tfrac12)/n`, :math:`j = 0 \dots n-1` — each sample stands for 1/n of the
    mass. (NeRF's code uses ``linspace(0, 1, n)``, whose end points are the pdf's support ends.)

    Args:
        bins: (..., M+1) sorted bin edges along each ray (e.g. the midpoints between coarse
            samples, or the coarse sample edges).
        weights: (..., M) non-negative weights (the coarse compositing weights); rows of zeros
            fall back to the uniform pdf. Not differentiated through: NeRF stops the gradient
            here, so the coarse network learns only from its own photometric loss.
        n: number of samples per ray, ≥ 1.
        deterministic: quantiles instead of random draws.
        generator: torch generator for the random draws (on bins' device).

    Returns:
        t: (..., n), sorted, within [bins[..., 0], bins[..., -1]], dtype of bins, detached.
        Finite for any weights (zero, NaN, huge, float16) and finite bins.

    >>> g = torch.Generator().manual_seed(0)
    >>> t = sample_pdf(torch.linspace(2.0, 6.0, 65).expand(8, 65), torch.rand(8, 64), 128,
    ...                generator=g)
    >>> t.shape, bool((t.diff(dim=-1) >= 0).all()), bool((t >= 2).all() & (t <= 6).all())
    (torch.Size([8, 128]), True, True)
    """
    if bins.ndim < 1 or weights.ndim < 1 or bins.shape[-1] != weights.shape[-1] + 1:
        raise ValueError(
            f"sample_pdf: bins must be (..., M+1) and weights (..., M); got bins "
            f"{tuple(bins.shape)} and weights {tuple(weights.shape)}"
        )
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(f"sample_pdf: n must be an int >= 1, got {n!r}")
    batch = torch.broadcast_shapes(bins.shape[:-1], weights.shape[:-1])
    with torch.no_grad():
        cdf = pdf_cdf(weights).expand(*batch, -1).contiguous()
        work = cdf.dtype
        edges = bins.detach().to(work).expand(*batch, -1).contiguous()
        if deterministic:
            u = (torch.arange(n, device=cdf.device, dtype=work) + 0.5) / n
            u = u.expand(*batch, n).contiguous()
        else:
            # n sorted i.i.d. U(0,1) without a sort: if E_1..E_{n+1} are i.i.d. Exp(1) and
            # S_k = E_1 + ... + E_k, then (S_1, ..., S_n)/S_{n+1} has exactly the law of the
            # order statistics of n uniforms (Rényi's representation); O(n) instead of a sort.
            e = torch.empty(*batch, n + 1, device=cdf.device, dtype=work)
            s = torch.cumsum(e.exponential_(generator=generator), dim=-1)
            u = s[..., :n] / s[..., n:]
            # in float32 the ratio rounds to exactly 1 for ~4e-3 of the rays at n = 20 000; a
            # u of 1 would be searched past the cdf and land in the last bin even when it has
            # no weight, so keep it below 1 (the largest float under 1 maps to the end of the
            # last bin with weight)
            u = u.clamp(max=1.0 - torch.finfo(work).eps / 2)
        # F[below] <= u < F[below+1]: with right=True a u on a plateau (zero-weight bins) is
        # assigned to the next bin with mass, so the denominator below is never zero for u < 1.
        m = weights.shape[-1]
        below = (torch.searchsorted(cdf, u, right=True) - 1).clamp(0, m - 1)
        above = below + 1
        cdf_lo, cdf_hi = cdf.gather(-1, below), cdf.gather(-1, above)
        lo, hi = edges.gather(-1, below), edges.gather(-1, above)
        denom = cdf_hi - cdf_lo
        frac = torch.where(denom > 0, (u - cdf_lo) / torch.where(denom > 0, denom, 1.0), 0.0)
        t = lo + frac.clamp(0.0, 1.0) * (hi - lo)
        # Rounding must not push a sample out of its bin (that would break sortedness).
        t = torch.minimum(torch.maximum(t, lo), hi)
    return t.to(bins.dtype)
