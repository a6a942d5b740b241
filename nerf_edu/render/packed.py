r"""Packed (flattened) samples: every ray keeps only the samples it needs.

Once empty space is skipped, rays carry different numbers of samples, so instead of an
``(n_rays, N)`` array the samples of all rays are stored one after the other — ``t_starts``,
``t_ends`` of shape ``(S,)`` and ``ray_indices`` ``(S,)`` saying which ray each belongs to, sorted
by ray and, within a ray, front to back (the layout of nerfacc and instant-ngp).

Compositing a packed batch is NeRF's eq. 3 per ray,

.. math::
    \hat C_r = \sum_{i \in r} T_i\,\alpha_i\,\mathbf c_i + T_{r}\,\mathbf c_{bg},\qquad
    T_i = \exp\Bigl(-\sum_{k \in r,\,k < i}\sigma_k\delta_k\Bigr),\qquad
    \delta_i = t^\text{end}_i - t^\text{start}_i .

:func:`composite_packed` scatters the packed samples into a zero-padded ``(n_rays, max_count)``
array and calls :func:`~nerf_edu.render.composite.composite` on it. Padding samples have
:math:`\sigma = \delta = 0`, hence :math:`\tau = \alpha = w = 0` and the transmittance is
unchanged, so the result is *the* batched result, digit for digit, and every property proven for
:func:`~nerf_edu.render.composite.composite` (log-space transmittance, finite gradients) holds.
A per-ray cumulative sum done as one global ``cumsum`` minus each ray's offset would be
cheaper in memory but subtracts large sums — the cancellation the log-space form exists to avoid.

>>> sigma = torch.tensor([1.0, 1.0, 2.0], dtype=torch.float64)
>>> color = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], dtype=torch.float64)
>>> t0, t1 = torch.tensor([0.0, 1.0, 0.5]).double(), torch.tensor([1.0, 2.0, 1.0]).double()
>>> out = composite_packed(sigma, color, t0, t1, torch.tensor([0, 0, 1]), n_rays=2)
>>> [round(v, 4) for v in out.opacity.tolist()]   # 1 - e^-2 and 1 - e^-1
[0.8647, 0.6321]
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from nerf_edu import kernels
from nerf_edu.render.composite import CompositeResult, composite

__all__ = [
    "PackedInfo",
    "PackedSamples",
    "composite_packed",
    "pack_info",
    "packed_to_padded",
    "packed_transmittance",
]


class PackedSamples(NamedTuple):
    """Samples of many rays in one flat list (``S`` samples in all)."""

    t_starts: Tensor  #: (S,) where each segment starts along its ray
    t_ends: Tensor  #: (S,) where it ends
    ray_indices: Tensor  #: (S,) int64, the ray of each sample, non-decreasing
    n_rays: int  #: number of rays (rays with no sample included)

    @property
    def deltas(self) -> Tensor:
        """:math:`\\delta_i = t^\\text{end}_i - t^\\text{start}_i`."""
        return self.t_ends - self.t_starts

    @property
    def t_mid(self) -> Tensor:
        return 0.5 * (self.t_starts + self.t_ends)

    @property
    def n_samples(self) -> int:
        return int(self.t_starts.shape[0])

    def select(self, mask: Tensor) -> PackedSamples:
        """The samples where ``mask`` (S,) is true (order, hence sortedness, kept)."""
        return PackedSamples(self.t_starts[mask], self.t_ends[mask], self.ray_indices[mask],
                             self.n_rays)

    def samples_per_ray(self) -> Tensor:
        """(n_rays,) int64 counts."""
        return torch.bincount(self.ray_indices, minlength=self.n_rays)


class PackedInfo(NamedTuple):
    """Where each ray's samples lie in the packed list."""

    counts: Tensor  #: (n_rays,) samples per ray
    first: Tensor  #: (n_rays,) index of each ray's first sample
    position: Tensor  #: (S,) index of each sample within its ray (0 = front)
    max_count: int  #: the largest count


def pack_info(ray_indices: Tensor, n_rays: int) -> PackedInfo:
    """Counts, first indices and within-ray positions of sorted packed samples.

    >>> pack_info(torch.tensor([0, 0, 2, 2, 2]), 3).position.tolist()
    [0, 1, 0, 1, 2]
    """
    if ray_indices.ndim != 1 or ray_indices.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"pack_info: ray_indices must be a 1-D integer tensor, got "
                         f"{ray_indices.dtype} {tuple(ray_indices.shape)}")
    ray_indices = ray_indices.long()
    if ray_indices.numel() and (
        bool((ray_indices[1:] < ray_indices[:-1]).any())
        or int(ray_indices[0]) < 0 or int(ray_indices[-1]) >= n_rays
    ):
        raise ValueError("pack_info: ray_indices must be sorted (non-decreasing) and in "
                         f"[0, n_rays={n_rays}); sort the samples by ray, front to back")
    counts = torch.bincount(ray_indices, minlength=n_rays)
    first = torch.cumsum(counts, 0) - counts
    position = torch.arange(ray_indices.numel(), device=ray_indices.device) - first[ray_indices]
    max_count = int(counts.max()) if n_rays and counts.numel() else 0
    return PackedInfo(counts, first, position, max_count)


def packed_to_padded(values: Tensor, info: PackedInfo, ray_indices: Tensor, n_rays: int) -> Tensor:
    """Scatter packed ``values`` (S, ...) into a zero-padded (n_rays, max_count, ...) array
    (differentiable)."""
    shape = (n_rays, max(info.max_count, 1), *values.shape[1:])
    return values.new_zeros(shape).index_put((ray_indices.long(), info.position), values)


def packed_transmittance(sigma: Tensor, deltas: Tensor, ray_indices: Tensor, n_rays: int) -> Tensor:
    r"""Transmittance :math:`T_i = \exp(-\sum_{k\in r,\,k<i}\sigma_k\delta_k)` at every packed
    sample (S,), computed per ray as :func:`~nerf_edu.render.composite.transmittance` does.

    >>> packed_transmittance(torch.ones(3), torch.ones(3), torch.tensor([0, 0, 1]), 2).tolist()
    [1.0, 0.3678794503211975, 1.0]
    """
    info = pack_info(ray_indices, n_rays)
    tau = packed_to_padded(sigma * deltas, info, ray_indices, n_rays)
    zero = torch.zeros_like(tau[:, :1])
    trans = torch.exp(-torch.cat([zero, torch.cumsum(tau, dim=-1)[:, :-1]], dim=-1))
    return trans[ray_indices.long(), info.position]


def composite_packed(
    sigma: Tensor,
    color: Tensor,
    t_starts: Tensor,
    t_ends: Tensor,
    ray_indices: Tensor,
    n_rays: int,
    background: Tensor | float | None = None,
    *,
    implementation: str = "auto",
) -> CompositeResult:
    r"""NeRF's eq. 3 on packed samples; equal to :func:`~nerf_edu.render.composite.composite`
    on the same samples laid out per ray.

    Args:
        sigma: (S,) densities; color: (S, C); t_starts, t_ends: (S,) segment ends, so
            :math:`\delta_i = t^\text{end}_i - t^\text{start}_i` and the depth uses the
            midpoints; ray_indices: (S,) sorted ray of each sample; n_rays: number of rays;
            background: as in ``composite``; implementation: ``"reference"`` pads and calls
            the reference :func:`~nerf_edu.render.composite.composite`, ``"auto"`` (default)
            composites each ray's samples in place with the fused CPU kernel where it applies.

    Returns:
        :class:`~nerf_edu.render.composite.CompositeResult` with ``rgb`` (n_rays, C),
        ``opacity`` and ``depth`` (n_rays,) per ray, and ``weights``, ``transmittance`` (S,)
        per packed sample. A ray with no samples gets the background and opacity 0.
    """
    s = sigma.shape[0]
    for name, x in (("color", color), ("t_starts", t_starts), ("t_ends", t_ends),
                    ("ray_indices", ray_indices)):
        if x.shape[0] != s:
            raise ValueError(f"composite_packed: '{name}' has {x.shape[0]} samples, sigma {s}")
    if sigma.ndim != 1 or color.ndim != 2:
        raise ValueError(f"composite_packed: sigma must be (S,) and color (S, C), got "
                         f"{tuple(sigma.shape)} and {tuple(color.shape)}")
    info = pack_info(ray_indices, n_rays)
    deltas = t_ends - t_starts
    t_mid = 0.5 * (t_starts + t_ends)
    if implementation != "reference" and kernels.usable(sigma, color, deltas, t_mid):
        bg = background
        if bg is not None:
            bg = torch.as_tensor(bg, dtype=sigma.dtype)
            bg = bg.expand(color.shape[1]) if bg.ndim == 0 else bg
        first = torch.cat([info.first, info.first.new_tensor([s])]) if n_rays else \
            torch.zeros(1, dtype=torch.int64)
        rgb, opacity, depth, weights, trans = kernels.composite_fused(sigma, color, deltas, t_mid,
                                                                      first, bg)
        return CompositeResult(rgb, weights, trans, opacity, depth)
    pad = lambda v: packed_to_padded(v, info, ray_indices, n_rays)  # noqa: E731
    out = composite(pad(sigma), pad(color), pad(deltas), background=background, t=pad(t_mid),
                    implementation="reference")
    rows, cols = ray_indices.long(), info.position
    return CompositeResult(out.rgb, out.weights[rows, cols], out.transmittance[rows, cols],
                           out.opacity, out.depth)
