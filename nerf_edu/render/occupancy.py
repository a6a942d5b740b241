r"""Leaving out empty space: instant-ngp's occupancy grid, ray marching, and early termination.

Most of a scene's box is empty, and a sample there costs a full field evaluation while adding
:math:`T\alpha\mathbf c \approx 0` to the pixel. Instant-NGP {cite}`mueller2022instant` keeps a
coarse grid of :math:`R^3` cells (R = 128) per *cascade*; cascade k covers the base box scaled
by :math:`2^k` about its centre (``n_cascades = 1 + ceil(log2 aabb_scale)``, so the fox's large
box is covered by nested, ever coarser grids). Each cell holds an estimate of the optical
thickness of one marching step, :math:`\sigma\,\Delta t`, updated every few training steps as a
decayed maximum

.. math::
    v_c \leftarrow \max\bigl(\lambda\,v_c,\
        \max_{\mathbf x \in S_c} \sigma(\mathbf x)\,\Delta t\bigr),
    \qquad \lambda = 0.95,

where :math:`S_c` are random points in the cell: every cell during the first
``warmup_steps`` updates, afterwards a random quarter of the cells plus as many cells drawn from
the occupied ones (cells not drawn only decay). A cell is *occupied* when
:math:`v_c > \min(0.01, \bar v)`, :math:`\bar v` the mean over cascade 0 (instant-ngp's
``grid_to_bitfield``, whose mean ``reduce_sum`` runs over the first cascade's cells).

:func:`march_rays` places samples at a fixed step :math:`\Delta t` and keeps only those whose
midpoint falls in an occupied cell of the finest cascade that contains it, returning
:class:`~nerf_edu.render.packed.PackedSamples`. :func:`render_packed` then applies early ray
termination (Chapter 2: drop samples with :math:`T_i < \varepsilon`) front to back in rounds,
with densities only and without gradients, and evaluates the field with gradients on the
samples that remain — the two-pass scheme of nerfacc. Every skip has a switch
(``grid=None``, ``epsilon=0``).

>>> grid = OccupancyGrid([[-1, -1, -1], [1, 1, 1]], resolution=8)
>>> _ = grid.update(0, lambda x: 100.0 * (x[:, 0] > 0), step_size=0.01)  # σ = 100 for x > 0
>>> grid.fraction_occupied(), grid.threshold_value()   # σΔt = 1 > min(0.01, mean = 0.5)
(0.5, 0.01)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from nerf_edu.render.packed import PackedSamples, composite_packed, pack_info

__all__ = [
    "OccupancyGrid",
    "PackedImage",
    "PackedRender",
    "PackedSamples",
    "composite_packed",
    "grid_coverage",
    "march_rays",
    "n_cascades_for",
    "render_packed",
    "render_packed_image",
    "terminate_packed",
]

DensityFn = Callable[[Tensor], Tensor]


def n_cascades_for(aabb_scale: float) -> int:
    """Cascades instant-ngp uses for a scene of ``aabb_scale``: the smallest K with
    :math:`2^{K-1} \\ge` aabb_scale.

    >>> [n_cascades_for(s) for s in (1, 2, 4, 16, 5)]
    [1, 2, 3, 5, 4]
    """
    if not aabb_scale >= 1:
        raise ValueError(f"n_cascades_for: aabb_scale must be >= 1, got {aabb_scale}")
    return 1 + math.ceil(math.log2(aabb_scale) - 1e-12)


class OccupancyGrid(nn.Module):
    r"""Occupancy grid with cascades (see the module docstring).

    Args:
        aabb: the base box ``((xmin, ymin, zmin), (xmax, ymax, zmax))``; cascade k covers it
            scaled by 2^k about its centre.
        resolution: R cells per axis per cascade (instant-ngp: 128).
        n_cascades: K (see :func:`n_cascades_for`).
        threshold: the optical thickness 0.01 in ``min(threshold, mean)``.
        decay: λ of the decayed maximum (0.95).
        warmup_steps: updates over all cells before switching to a fraction (instant-ngp: 256
            training steps).
        fraction: of the cells drawn uniformly per update after warm-up (1/4), and again from
            the occupied ones.

    Buffers (saved in the state_dict): ``values`` (K, R³) float32 :math:`\sigma\Delta t`,
    ``occupied`` (K, R³) bool, ``n_updates``. A new grid marks every cell occupied, so
    rendering before the first update skips nothing.
    """

    def __init__(
        self,
        aabb: Sequence[Sequence[float]] | Tensor,
        resolution: int = 128,
        n_cascades: int = 1,
        *,
        threshold: float = 0.01,
        decay: float = 0.95,
        warmup_steps: int = 256,
        fraction: float = 0.25,
    ) -> None:
        super().__init__()
        aabb = torch.as_tensor(aabb, dtype=torch.float32)
        if aabb.shape != (2, 3) or not bool(torch.all(aabb[1] > aabb[0])):
            raise ValueError(f"OccupancyGrid: aabb must be ((xmin, ymin, zmin), (xmax, ymax, "
                             f"zmax)) with max > min, got {aabb.tolist()}")
        for name, value in (("resolution", resolution), ("n_cascades", n_cascades)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"OccupancyGrid: {name} must be an int >= 1, got {value!r}")
        if not 0 < decay <= 1 or not 0 < fraction <= 1 or not threshold > 0:
            raise ValueError("OccupancyGrid: need 0 < decay <= 1, 0 < fraction <= 1, threshold > 0")
        self.resolution, self.n_cascades = resolution, n_cascades
        self.threshold, self.decay = float(threshold), float(decay)
        self.warmup_steps, self.fraction = int(warmup_steps), float(fraction)
        center, half = (aabb[0] + aabb[1]) / 2, (aabb[1] - aabb[0]) / 2
        scales = 2.0 ** torch.arange(n_cascades, dtype=torch.float32)
        self.register_buffer("lo", center - scales[:, None] * half)  # (K, 3)
        self.register_buffer("hi", center + scales[:, None] * half)
        n_cells = resolution**3
        self.register_buffer("values", torch.zeros(n_cascades, n_cells))
        self.register_buffer("occupied", torch.ones(n_cascades, n_cells, dtype=torch.bool))
        self.register_buffer("n_updates", torch.zeros((), dtype=torch.int64))

    @classmethod
    def for_scene(cls, aabb: Sequence[Sequence[float]] | Tensor, aabb_scale: float = 1.0,
                  resolution: int = 128, **kwargs) -> OccupancyGrid:
        """instant-ngp's layout for a scene box ``aabb`` that is the unit scene grown
        ``aabb_scale`` times: the base cascade covers the box shrunk ``aabb_scale`` times about
        its centre and :func:`n_cascades_for` (aabb_scale) doubled cascades cover the whole box.

        >>> OccupancyGrid.for_scene([[-2, -2, -2], [2, 2, 2]], 4, resolution=8).aabb[1].tolist()
        [2.0, 2.0, 2.0]
        """
        aabb = torch.as_tensor(aabb, dtype=torch.float32)
        center, half = (aabb[0] + aabb[1]) / 2, (aabb[1] - aabb[0]) / 2 / aabb_scale
        return cls(torch.stack([center - half, center + half]), resolution,
                   n_cascades_for(aabb_scale), **kwargs)

    @property
    def aabb(self) -> Tensor:
        """The outermost cascade's box (2, 3): where the scene (and the field) lives."""
        return torch.stack([self.lo[-1], self.hi[-1]])

    @property
    def n_cells(self) -> int:
        return self.resolution**3

    def fraction_occupied(self, cascade: int | None = None) -> float:
        occ = self.occupied if cascade is None else self.occupied[cascade]
        return float(occ.float().mean())

    def cell_size(self) -> Tensor:
        """(K, 3) edge lengths of a cell per cascade."""
        return (self.hi - self.lo) / self.resolution

    # -- points <-> cells ---------------------------------------------------------------------

    def cell_coords(self, cells: Tensor) -> Tensor:
        """Flat cell indices (...,) → integer (i, j, k) coordinates (..., 3), x fastest."""
        r = self.resolution
        return torch.stack([cells % r, (cells // r) % r, cells // (r * r)], dim=-1)

    def locate(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The finest cascade containing each point and its cell there.

        points (..., 3) → cascade (...,) int64, cell (...,) int64 flat index, inside (...,)
        bool (False outside the outermost box; cascade and cell are then clamped, meaningless).
        """
        p = points if points.is_floating_point() else points.float()
        lo_all, hi_all = self.lo.to(p.dtype), self.hi.to(p.dtype)  # classify in the points' dtype
        center = (lo_all[0] + hi_all[0]) / 2
        half = (hi_all[0] - lo_all[0]) / 2
        extent = ((p - center).abs() / half).amax(dim=-1)  # 1 on the base box's surface
        cascade = torch.ceil(torch.log2(extent.clamp(min=1.0))).long()
        inside = cascade < self.n_cascades
        cascade = cascade.clamp(max=self.n_cascades - 1)
        lo, hi = lo_all[cascade], hi_all[cascade]
        ijk = ((p - lo) / (hi - lo) * self.resolution).floor().long().clamp(0, self.resolution - 1)
        r = self.resolution
        cell = ijk[..., 0] + r * (ijk[..., 1] + r * ijk[..., 2])
        return cascade, cell, inside

    def is_occupied(self, points: Tensor) -> Tensor:
        """(..., 3) → (...,) bool: inside the grid and in an occupied cell."""
        cascade, cell, inside = self.locate(points)
        return inside & self.occupied[cascade, cell]

    def cell_points(self, cascade: int, cells: Tensor, generator: torch.Generator | None = None
                    ) -> Tensor:
        """A uniformly random point in each of ``cells`` (M,) of ``cascade``: (M, 3)."""
        u = torch.rand(cells.shape[0], 3, generator=generator, device=cells.device)
        coords = self.cell_coords(cells).to(u.dtype) + u
        lo, hi = self.lo[cascade], self.hi[cascade]
        return lo + coords / self.resolution * (hi - lo)

    # -- the update rule ----------------------------------------------------------------------

    def threshold_value(self) -> float:
        """:math:`\\min(0.01, \\bar v)`, :math:`\\bar v` the mean of cascade 0's cells."""
        return min(self.threshold, float(self.values[0].clamp(min=0).mean()))

    @torch.no_grad()
    def update(
        self,
        step: int,
        density_fn: DensityFn,
        step_size: float,
        generator: torch.Generator | None = None,
        chunk: int = 2**18,
    ) -> dict:
        r"""One update: evaluate :math:`\sigma\Delta t` at a random point of the chosen cells,
        take the decayed maximum, re-threshold. ``density_fn`` maps points (M, 3) to σ (M,).
        ``step`` < ``warmup_steps`` updates every cell. Returns what it did (cells evaluated,
        threshold, fraction occupied)."""
        if not step_size > 0:
            raise ValueError(f"OccupancyGrid.update: step_size must be > 0, got {step_size}")
        n = self.n_cells
        fresh = torch.zeros_like(self.values)
        evaluated = 0
        for k in range(self.n_cascades):
            if step < self.warmup_steps:
                cells = torch.arange(n, device=self.values.device)
            else:
                m = max(1, int(n * self.fraction))
                uniform = torch.randint(0, n, (m,), generator=generator, device=self.values.device)
                occupied = torch.nonzero(self.occupied[k]).squeeze(-1)
                pick = torch.randint(0, max(1, occupied.numel()), (m,), generator=generator,
                                     device=self.values.device)
                cells = torch.cat([uniform, occupied[pick]]) if occupied.numel() else uniform
            points = self.cell_points(k, cells, generator)
            sigma = torch.cat([density_fn(points[i : i + chunk]).reshape(-1).float()
                               for i in range(0, points.shape[0], chunk)])
            thickness = torch.nan_to_num(sigma * step_size, nan=0.0).clamp(min=0)
            fresh[k].scatter_reduce_(0, cells, thickness, reduce="amax")
            evaluated += cells.numel()
        self.values.copy_(torch.maximum(self.values * self.decay, fresh))
        thr = self.threshold_value()
        self.occupied.copy_(self.values > thr)
        self.n_updates += 1
        return {"cells_evaluated": evaluated, "threshold": thr,
                "fraction_occupied": self.fraction_occupied()}


@torch.no_grad()
def grid_coverage(grid: OccupancyGrid, density_fn: DensityFn, step_size: float, *,
                  points_per_cell: int = 32, cascade: int = 0,
                  generator: torch.Generator | None = None, chunk: int = 2**18) -> dict:
    r"""How well ``grid`` marks what matters, measured with ``points_per_cell`` fresh random
    points in every cell of ``cascade`` (far more than the one point per cell an update takes):
    ``cells_that_matter`` — cells whose largest measured :math:`\sigma\Delta t` exceeds the
    grid's threshold; ``missed_cells`` — the fraction of those the grid leaves unmarked (the
    marcher skips them); ``missed_points`` — the fraction of the points whose
    :math:`\sigma\Delta t` exceeds the threshold that lie in unmarked cells (for a field
    with an exponential density every point has :math:`\sigma > 0`; these are the points
    whose density counts)."""
    n = grid.n_cells
    cells = torch.arange(n, device=grid.values.device).repeat(points_per_cell)
    points = grid.cell_points(cascade, cells, generator)
    sigma = torch.cat([density_fn(points[i:i + chunk]).reshape(-1).float()
                       for i in range(0, points.shape[0], chunk)])
    thickness = torch.nan_to_num(sigma * step_size, nan=0.0).clamp(min=0)
    best = torch.zeros(n, device=thickness.device).scatter_reduce_(0, cells, thickness, "amax")
    threshold = grid.threshold_value()
    matter = best > threshold
    marked = grid.occupied[cascade]
    positive = thickness > threshold
    return {"cells_that_matter": int(matter.sum()),
            "missed_cells": float((matter & ~marked).sum()) / max(1, int(matter.sum())),
            "missed_points": float((positive & ~marked[cells]).sum())
            / max(1, int(positive.sum()))}


# --------------------------------------------------------------------------------------------
# Ray marching through the grid
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def march_rays(
    origins: Tensor,
    directions: Tensor,
    near: Tensor,
    far: Tensor,
    step_size: float,
    grid: OccupancyGrid | None = None,
    *,
    max_samples: int | None = None,
    generator: torch.Generator | None = None,
    chunk: int = 2**22,
) -> PackedSamples:
    r"""Fixed-step samples :math:`t^\text{start}_i = t_\text{near} + i\,\Delta t`,
    :math:`t^\text{end}_i = \min(t^\text{start}_i + \Delta t, t_\text{far})`, kept where the
    segment's midpoint lies in an occupied cell of ``grid`` (all kept when ``grid`` is None).

    origins, directions: (R, 3); near, far: (R,) (a ray with far <= near gets no sample).
    Returns :class:`~nerf_edu.render.packed.PackedSamples` sorted by ray, front to back.
    ``chunk`` bounds the rays × steps examined at once.

    ``max_samples``: a ray that keeps :math:`n > n_\max` samples keeps every k-th of them,
    :math:`k = \lceil n / n_\max \rceil`, each widened about its midpoint to k steps (so
    :math:`\sum\delta` over the ray changes by less than k steps): a k-times coarser
    quadrature of the same occupied stretches. It bounds what a ray costs before the grid has
    pruned (a capture whose rays cross a large box at a fine step) and changes nothing once
    every ray keeps at most :math:`n_\max`. With ``generator`` the first kept sample is drawn
    at random among the first k (training: each coarse sample stands for its k steps without
    bias); without it, the middle one.
    """
    if origins.ndim != 2 or origins.shape[-1] != 3 or directions.shape != origins.shape:
        raise ValueError(f"march_rays: origins and directions must be (R, 3), got "
                         f"{tuple(origins.shape)} and {tuple(directions.shape)}")
    if not step_size > 0:
        raise ValueError(f"march_rays: step_size must be > 0, got {step_size}")
    n_rays = origins.shape[0]
    span = (far - near).clamp(min=0)
    n_steps = int(torch.ceil(span.max() / step_size).item()) if n_rays else 0
    starts, ends, rays = [], [], []
    rows = max(1, chunk // max(1, n_steps))
    steps = torch.arange(n_steps, device=origins.device, dtype=origins.dtype)
    for r0 in range(0, n_rays, rows):
        sl = slice(r0, min(n_rays, r0 + rows))
        t0 = near[sl, None] + steps * step_size  # (r, n_steps)
        keep = t0 < far[sl, None]
        t1 = torch.minimum(t0 + step_size, far[sl, None])
        if grid is not None:
            mid = origins[sl, None] + directions[sl, None] * (0.5 * (t0 + t1))[..., None]
            keep &= grid.is_occupied(mid)
        if max_samples is not None:
            t0, t1, keep = _thin(t0, t1, keep, max_samples, generator)
        r_idx, s_idx = torch.nonzero(keep, as_tuple=True)
        starts.append(t0[r_idx, s_idx])
        ends.append(t1[r_idx, s_idx])
        rays.append(r_idx + r0)
    if not starts:
        empty = origins.new_zeros(0)
        return PackedSamples(empty, empty, torch.zeros(0, dtype=torch.int64), n_rays)
    return PackedSamples(torch.cat(starts), torch.cat(ends), torch.cat(rays), n_rays)


def _thin(t0: Tensor, t1: Tensor, keep: Tensor, max_samples: int,
          generator: torch.Generator | None) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`march_rays`'s ``max_samples`` on one chunk of rays: (r, n_steps) segment ends and
    keep mask → the same with every k-th kept sample of each ray kept, widened to k steps."""
    counts = keep.sum(dim=1, keepdim=True)  # (r, 1)
    k = torch.div(counts + max_samples - 1, max_samples, rounding_mode="floor").clamp(min=1)
    if bool((k == 1).all()):
        return t0, t1, keep
    rank = torch.cumsum(keep, dim=1) - 1  # position among the ray's kept samples
    if generator is not None:
        phase = (torch.rand(k.shape, generator=generator, device=k.device) * k).long()
        phase = torch.minimum(phase, k - 1)
    else:
        phase = torch.div(k - 1, 2, rounding_mode="floor")
    keep = keep & (torch.remainder(rank - phase, k) == 0)
    mid, half = 0.5 * (t0 + t1), 0.5 * (t1 - t0) * k.to(t0.dtype)
    return mid - half, mid + half, keep


@torch.no_grad()
def terminate_packed(
    density_fn: Callable[[Tensor], Tensor],
    samples: PackedSamples,
    epsilon: float,
    chunk: int = 32,
) -> tuple[Tensor, int]:
    r"""Early ray termination on packed samples: keep sample i while
    :math:`T_i = \exp(-\sum_{k<i}\sigma_k\delta_k) \ge \varepsilon`.

    Front to back in rounds of ``chunk`` samples per ray, evaluating ``density_fn`` (packed
    sample indices (M,) → σ (M,)) only for rays still alive, so samples behind a terminated ray
    are never evaluated. Returns the keep mask (S,) and the number of density evaluations.
    ``epsilon = 0`` keeps everything without evaluating.
    """
    s = samples.n_samples
    if epsilon == 0 or s == 0:
        return torch.ones(s, dtype=torch.bool, device=samples.t_starts.device), 0
    if not 0 < epsilon < 1:
        raise ValueError(f"terminate_packed: epsilon must be in [0, 1), got {epsilon}")
    max_tau = -math.log(epsilon)
    info = pack_info(samples.ray_indices, samples.n_rays)
    deltas = samples.deltas
    keep = torch.zeros(s, dtype=torch.bool, device=deltas.device)
    tau_front = deltas.new_zeros(samples.n_rays)
    evaluated = 0
    offsets = torch.arange(chunk, device=deltas.device)
    for start in range(0, info.max_count, chunk):
        alive = torch.nonzero((tau_front <= max_tau) & (info.counts > start)).squeeze(-1)
        if alive.numel() == 0:
            break
        pos = start + offsets  # (chunk,)
        valid = pos[None, :] < info.counts[alive, None]  # (A, chunk)
        index = (info.first[alive, None] + pos[None, :]).clamp(max=s - 1)
        flat = index[valid]
        tau = torch.zeros(valid.shape, dtype=deltas.dtype, device=deltas.device)
        tau[valid] = density_fn(flat).to(deltas.dtype) * deltas[flat]
        evaluated += flat.numel()
        inclusive = torch.cumsum(tau, dim=-1)
        exclusive = tau_front[alive, None] + torch.cat(
            [torch.zeros_like(inclusive[:, :1]), inclusive[:, :-1]], dim=-1)
        ok = (exclusive <= max_tau) & valid
        keep[index[ok]] = True
        tau_front[alive] += torch.where(ok, tau, 0.0).sum(dim=-1)
    return keep, evaluated


class PackedRender(NamedTuple):
    """What :func:`render_packed` returns."""

    rgb: Tensor  #: (R, 3)
    opacity: Tensor  #: (R,)
    depth: Tensor  #: (R,)
    samples_marched: int  #: samples left after the occupancy grid
    samples_density: int  #: density-only evaluations of the termination pass
    samples_evaluated: int  #: full (σ, c) evaluations with gradients
    samples_dense: int  #: what the same fixed step without any skipping would evaluate


def render_packed(
    field: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]],
    origins: Tensor,
    directions: Tensor,
    near: Tensor,
    far: Tensor,
    *,
    step_size: float,
    grid: OccupancyGrid | None = None,
    epsilon: float = 1e-4,
    density_fn: DensityFn | None = None,
    background: Tensor | float | None = None,
    chunk: int = 32,
    max_samples: int | None = None,
    generator: torch.Generator | None = None,
) -> PackedRender:
    """March (skipping empty cells when ``grid`` is given), terminate early (when ``epsilon`` >
    0, evaluating densities without gradients through ``density_fn``, default
    ``field(x, d)[0]``), evaluate ``field(points, dirs) -> (sigma, rgb)`` on the remaining
    samples and composite them (:func:`~nerf_edu.render.packed.composite_packed`).

    origins, directions: (R, 3); near, far: (R,). ``max_samples``, ``generator``: the cap on
    samples per ray of :func:`march_rays`.
    """
    samples = march_rays(origins, directions, near, far, step_size, grid,
                         max_samples=max_samples, generator=generator)
    dense = int(torch.ceil((far - near).clamp(min=0) / step_size).sum())
    marched = samples.n_samples

    def points_of(sel: PackedSamples | Tensor):
        if isinstance(sel, PackedSamples):
            t, rays = sel.t_mid, sel.ray_indices
        else:
            t, rays = samples.t_mid[sel], samples.ray_indices[sel]
        return origins[rays] + directions[rays] * t[:, None], directions[rays]

    if density_fn is None:
        density_fn = lambda x: field(x, torch.zeros_like(x))[0]  # noqa: E731
    keep, n_density = terminate_packed(lambda idx: density_fn(points_of(idx)[0]), samples,
                                       epsilon, chunk)
    if not bool(keep.all()):
        samples = samples.select(keep)
    x, d = points_of(samples)
    sigma, rgb = field(x, d)
    out = composite_packed(sigma, rgb, samples.t_starts, samples.t_ends, samples.ray_indices,
                           samples.n_rays, background=background)
    return PackedRender(out.rgb, out.opacity, out.depth, marched, n_density,
                        samples.n_samples, dense)



class PackedImage(NamedTuple):
    """What :func:`render_packed_image` returns."""

    rgb: Tensor  #: (H, W, C)
    samples: int  #: field evaluations, density-only ones included
    samples_evaluated: int  #: full (σ, c) evaluations
    samples_dense: int  #: what the same fixed step without any skipping would evaluate


@torch.no_grad()
def render_packed_image(
    field,
    origins: Tensor,
    directions: Tensor,
    aabb: Tensor,
    *,
    step_size: float,
    grid: OccupancyGrid | None = None,
    epsilon: float = 1e-4,
    density_fn: DensityFn | None = None,
    background: Tensor | float | None = None,
    near_min: float = 0.05,
    chunk: int = 4096,
    max_samples: int | None = None,
) -> PackedImage:
    """Render an image's rays (H, W, 3) with :func:`render_packed` in chunks of ``chunk`` rays,
    between where each ray enters and leaves ``aabb`` (2, 3) (at least ``near_min`` ahead);
    ``max_samples``: :func:`march_rays`'s cap per ray. Returns a :class:`PackedImage`:
    ``rgb`` (H, W, 3), field evaluations (density-only ones included), full evaluations, and
    what the same step would evaluate without any skip."""
    from nerf_edu.render.rays import ray_aabb

    shape = origins.shape[:-1]
    o, d = origins.reshape(-1, 3), directions.reshape(-1, 3)
    if density_fn is None and hasattr(field, "density"):
        density_fn = field.density
    parts, samples, evaluated, dense = [], 0, 0, 0
    for s in range(0, o.shape[0], chunk):
        oc, dc = o[s:s + chunk], d[s:s + chunk]
        near, far, _ = ray_aabb(oc, dc, aabb[0], aabb[1])
        near = near.clamp(min=near_min)
        far = torch.maximum(far, near)
        out = render_packed(field, oc, dc, near, far, step_size=step_size, grid=grid,
                            epsilon=epsilon, density_fn=density_fn, background=background,
                            max_samples=max_samples)
        parts.append(out.rgb)
        samples += out.samples_evaluated + out.samples_density
        evaluated += out.samples_evaluated
        dense += out.samples_dense
    return PackedImage(torch.cat(parts).reshape(*shape, -1), samples, evaluated, dense)
