r"""Compositing: NeRF's quadrature of the volume rendering equation (its eq. 3).

Along a ray cut into segments of length :math:`\delta_i` in which the density :math:`\sigma_i`
and the colour :math:`\mathbf c_i` are constant, the volume rendering equation is solved exactly by

.. math::
    \hat C = \sum_{i=0}^{N-1} T_i\,\alpha_i\,\mathbf c_i + T_N\,\mathbf c_{bg},\qquad
    \alpha_i = 1 - e^{-\sigma_i\delta_i},\qquad
    T_i = \exp\Bigl(-\sum_{k<i}\sigma_k\delta_k\Bigr),

because :math:`T_i\alpha_i = T_i - T_{i+1}` is exactly the probability that the ray ends in
segment :math:`i`. The code follows the equation term by term, in the forms that stay accurate:

* the optical depth :math:`\tau_i = \sigma_i\delta_i` is summed (an *exclusive* cumulative sum)
  and exponentiated once, instead of multiplying :math:`\prod_k (1-\alpha_k)`, which underflows
  and needs an :math:`\varepsilon` to avoid a zero that it then biases;
* :math:`\alpha_i` is ``-expm1(-tau)``, exact to the last bit when :math:`\tau_i \ll 1` where
  ``1 - exp(-tau)`` loses every digit;
* nothing is ever subtracted from a sum, so ``inf - inf`` cannot arise, and every derivative is a
  product of bounded factors (:math:`e^{-\tau} \le 1`, :math:`T \le 1`) with an input.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from nerf_edu import kernels

__all__ = ["IMPLEMENTATIONS", "CompositeResult", "alpha", "composite", "optical_depth",
           "transmittance"]

_HALF = (torch.float16, torch.bfloat16)
#: ``auto``: the fused CPU kernel where it applies, else the reference; ``fused``: the same;
#: ``reference``: always the torch code of :func:`composite`.
IMPLEMENTATIONS = ("auto", "fused", "reference")


class CompositeResult(NamedTuple):
    """What :func:`composite` returns (``...`` is the rays' batch shape, ``N`` samples, ``C``
    colour channels)."""

    rgb: Tensor  #: (..., C) the pixel colour :math:`\hat C`
    weights: Tensor  #: (..., N) :math:`w_i = T_i\alpha_i`, where the ray ends
    transmittance: Tensor  #: (..., N) :math:`T_i`, the light left when reaching sample i
    opacity: Tensor  #: (...) :math:`1 - T_N = \sum_i w_i`
    depth: Tensor | None  #: (...) :math:`\sum_i w_i t_i` when ``t`` is given, else None


def optical_depth(sigma: Tensor, deltas: Tensor) -> Tensor:
    r"""Optical depth of each segment, :math:`\tau_i = \sigma_i\,\delta_i` (shape ``(..., N)``).

    >>> optical_depth(torch.tensor([0.0, 2.0]), torch.tensor([1e10, 0.25])).tolist()
    [0.0, 0.5]
    """
    return sigma * deltas


def transmittance(tau: Tensor) -> Tensor:
    r"""Transmittance before each segment and after the last,
    :math:`T_i = \exp(-\sum_{k<i}\tau_k)` for :math:`i = 0..N`: shape ``(..., N + 1)``.

    The exclusive cumulative sum is formed by prepending a zero to the inclusive one (never as
    ``cumsum - tau``, which is ``inf - inf = nan`` once the sum overflows and loses digits when
    it is large).

    >>> transmittance(torch.tensor([0.5, 1.0, 1e30])).tolist()   # exp(0), exp(-.5), exp(-1.5), 0
    [1.0, 0.6065306663513184, 0.22313016653060913, 0.0]
    """
    zero = tau.new_zeros((*tau.shape[:-1], 1))  # also for N = 0 samples: T_0 = 1
    return torch.exp(-torch.cat([zero, torch.cumsum(tau, dim=-1)], dim=-1))


def alpha(tau: Tensor) -> Tensor:
    r"""Opacity of each segment, :math:`\alpha_i = 1 - e^{-\tau_i}`, computed as
    ``-expm1(-tau)`` (shape ``(..., N)``): correct to the last digit for tiny
    :math:`\tau` (:math:`\tau - \tau^2/2`), where ``1 - exp(-tau)`` gives
    ``9.999778782798785e-13`` (5 digits).

    >>> alpha(torch.tensor([1e-12, 1.0, 1e6], dtype=torch.float64)).tolist()
    [9.999999999995e-13, 0.6321205588285577, 1.0]
    """
    return -torch.expm1(-tau)


def _compute_dtype(*tensors: Tensor) -> tuple[torch.dtype, torch.dtype]:
    if not all(x.is_floating_point() for x in tensors):
        raise ValueError(f"composite: 'sigma', 'color' and 'deltas' must be floating point "
                         f"tensors, got {[str(x.dtype) for x in tensors]}; convert with .float()")
    dtype = tensors[0].dtype
    for x in tensors[1:]:
        dtype = torch.promote_types(dtype, x.dtype)
    return dtype, (torch.float32 if dtype in _HALF else dtype)


def _widen(x: Tensor, dtype: torch.dtype, compute: torch.dtype) -> Tensor:
    if compute == dtype:
        return x
    # half precision: accumulate in float32 (as torch.autocast does for cumsum and exp); an
    # input that overflowed to inf becomes the format's largest number, so that 0 * inf
    # (a zero density across an "infinite" segment) is 0 instead of nan.
    return x.to(compute).clamp(max=torch.finfo(dtype).max)


def composite(
    sigma: Tensor,
    color: Tensor,
    deltas: Tensor,
    background: Tensor | float | None = None,
    t: Tensor | None = None,
    *,
    implementation: str = "auto",
) -> CompositeResult:
    r"""Composite samples along rays (NeRF eq. 3), exactly for piecewise-constant media.

    .. math::
        \hat C = \sum_{i=0}^{N-1} w_i\,\mathbf c_i + T_N\,\mathbf c_{bg},\quad
        w_i = T_i\,\alpha_i,\quad \alpha_i = -\mathrm{expm1}(-\sigma_i\delta_i),\quad
        T_i = \exp\Bigl(-\sum_{k<i}\sigma_k\delta_k\Bigr)

    Args:
        sigma: densities :math:`\sigma_i \ge 0`, shape ``(..., N)``.
        color: colours :math:`\mathbf c_i`, shape ``(..., N, C)``.
        deltas: segment lengths :math:`\delta_i \ge 0`, shape ``(..., N)`` (or broadcastable).
        background: colour behind the medium, shape ``(C,)``, ``(..., C)`` or a float; ``None``
            means black (nothing is added).
        t: sample distances, shape ``(..., N)``; gives ``depth`` :math:`= \sum_i w_i t_i`.
        implementation: ``"reference"`` — the torch code below, line by line the equations;
            ``"fused"`` / ``"auto"`` (default) — the same numbers from one fused CPU kernel
            (:mod:`nerf_edu.kernels`) where it applies (CPU, float32 / float64), else the
            reference.

    Returns:
        :class:`CompositeResult` ``(rgb, weights, transmittance, opacity, depth)`` in the input
        dtype. float16/bfloat16 inputs are computed in float32 and returned in their own dtype.
        Values and gradients are finite for every :math:`\sigma, \delta \in [0, 10^{10}]` in
        float32 and float64. A ray with no samples (N = 0) gets ``rgb`` = background (0
        when None), ``opacity`` 0, ``depth`` 0 and empty ``weights`` / ``transmittance``.
        Values are not checked for negativity or nan (a full pass over the
        data each); ``opacity`` is :math:`-\mathrm{expm1}(-\sum_i\tau_i)`, equal to
        :math:`\sum_i w_i` up to rounding and never above 1.

    Worked example: two segments of optical depth :math:`\ln 2` each, red then green, in front
    of a white background. :math:`T = (1, \tfrac12)`, :math:`\alpha = (\tfrac12, \tfrac12)`,
    :math:`w = (\tfrac12, \tfrac14)`, :math:`T_N = \tfrac14`, so
    :math:`\hat C = \tfrac12(1,0,0) + \tfrac14(0,1,0) + \tfrac14(1,1,1)`.

    >>> import math
    >>> out = composite(torch.tensor([1.0, 1.0], dtype=torch.float64),
    ...                 torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64),
    ...                 torch.full((2,), math.log(2), dtype=torch.float64), background=1.0)
    >>> [round(v, 12) for v in out.rgb.tolist()], [round(v, 12) for v in out.weights.tolist()]
    ([0.75, 0.5, 0.25], [0.5, 0.25])
    >>> round(out.opacity.item(), 12)
    0.75
    """
    for name, x in (("sigma", sigma), ("color", color), ("deltas", deltas)):
        if not isinstance(x, Tensor):
            raise ValueError(f"composite: '{name}' must be a torch.Tensor, got {type(x).__name__}")
    if sigma.ndim < 1:
        raise ValueError("composite: 'sigma' must have shape (..., N) with N samples per ray")
    if color.ndim != sigma.ndim + 1 or color.shape[:-1] != sigma.shape:
        raise ValueError(f"composite: 'color' must have shape sigma.shape + (C,) = "
                         f"{tuple(sigma.shape)} + (C,), got {tuple(color.shape)}")
    try:
        torch.broadcast_shapes(deltas.shape, sigma.shape)
    except RuntimeError:
        raise ValueError(f"composite: 'deltas' shape {tuple(deltas.shape)} does not broadcast "
                         f"to sigma's {tuple(sigma.shape)}") from None
    if t is not None and (not isinstance(t, Tensor) or t.shape[-1:] != sigma.shape[-1:]):
        raise ValueError(f"composite: 't' must be a tensor of shape (..., N) = "
                         f"{tuple(sigma.shape)}, got {getattr(t, 'shape', type(t).__name__)}")
    dtype, compute = _compute_dtype(sigma, color, deltas)
    if implementation not in IMPLEMENTATIONS:
        raise ValueError(f"composite: 'implementation' must be one of {IMPLEMENTATIONS}, got "
                         f"{implementation!r}")
    if implementation != "reference" and sigma.shape[-1] > 0 and kernels.usable(sigma, color,
                                                                                 deltas, t):
        return _composite_fused(sigma, color, deltas, background, t)

    tau = optical_depth(_widen(sigma, dtype, compute), _widen(deltas, dtype, compute))
    trans = transmittance(tau)  # (..., N + 1)
    weights = trans[..., :-1] * alpha(tau)
    rgb = (weights[..., None] * _widen(color, dtype, compute)).sum(dim=-2)
    residual = trans[..., -1]  # T_N: what reaches the background
    opacity = -torch.expm1(-tau.sum(dim=-1))
    if background is not None:
        bg = torch.as_tensor(background, dtype=compute, device=rgb.device)
        rgb = rgb + residual[..., None] * bg
    depth = None
    if t is not None:
        depth = (weights * t.to(compute)).sum(dim=-1).to(dtype)
    if compute != dtype:
        rgb, weights, opacity = rgb.to(dtype), weights.to(dtype), opacity.to(dtype)
        return CompositeResult(rgb, weights, trans[..., :-1].to(dtype), opacity, depth)
    return CompositeResult(rgb, weights, trans[..., :-1], opacity, depth)


def _composite_fused(sigma: Tensor, color: Tensor, deltas: Tensor, background, t) -> \
        CompositeResult:
    """:func:`composite` through :func:`nerf_edu.kernels.composite_fused`: the batch (..., N)
    as R equal-length rays."""
    batch, n, c = sigma.shape[:-1], sigma.shape[-1], color.shape[-1]
    r = sigma[..., 0].numel()
    first = torch.arange(r + 1, dtype=torch.int64) * n
    flat = lambda x: x.expand(sigma.shape).reshape(-1)  # noqa: E731
    bg = None
    if background is not None:
        bg = torch.as_tensor(background, dtype=sigma.dtype)
        bg = bg.expand(c) if bg.ndim == 0 else bg
        bg = bg if bg.ndim == 1 else bg.expand(*batch, c).reshape(r, c)
    rgb, opacity, depth, weights, trans = kernels.composite_fused(
        flat(sigma), color.reshape(-1, c), flat(deltas), None if t is None else flat(t), first,
        bg)
    return CompositeResult(rgb.reshape(*batch, c), weights.reshape(sigma.shape),
                           trans.reshape(sigma.shape), opacity.reshape(batch),
                           None if t is None else depth.reshape(batch))
