r"""The skip: samples farther than :math:`\epsilon` from the frame's mesh never reach the field.

INSTA drops every ray sample farther than :math:`\epsilon = 2.5` cm from the tracked mesh of its
frame. Deciding that takes a nearest-triangle query (:mod:`nerf_edu.avatar.bvh`) — the most
expensive thing a step does per sample — so two cheaper facts come first.

**A conservative voxel band.** The distance to the mesh, :math:`d(\mathbf p)`, is 1-Lipschitz:
:math:`|d(\mathbf p) - d(\mathbf q)| \le \lVert\mathbf p - \mathbf q\rVert`. Every point of a
cube of side :math:`h` lies within :math:`\tfrac{\sqrt3}{2}h` of its centre :math:`\mathbf c`,
so a cube can hold a point within :math:`\epsilon` of the mesh only if

.. math:: d(\mathbf c) \le \epsilon + \tfrac{\sqrt3}{2}\,h .

:class:`BandGrid` marks exactly the cubes that pass this test, coarse to fine: cubes of side
:math:`2^L h` first, then the eight children of each marked cube, down to side :math:`h`; a
child of an unmarked cube cannot pass (it lies inside its parent), so nothing is lost. Built
with one query per visited cube centre — about 2·10⁴ queries for a head at :math:`h` = 1 cm,
tens of milliseconds — it is *exact in what it keeps*: a sample outside the marked cubes is
provably farther than :math:`\epsilon`, and only samples inside them are queried.

**Rays that miss the band.** A ray is marched only between where it enters and leaves the box
of the marked cubes, and :meth:`BandGrid.pixel_box` gives the rectangle of pixels whose rays can
reach that box at all; the rest of the image is background without a single query.

:func:`march_rays` puts it together for a batch of rays of one frame: ``n_samples`` stratified
samples between the box's entry and exit, the voxel test, the exact query for the survivors,
the threshold, and the map of the kept samples into the canonical space through their nearest
triangle (:mod:`nerf_edu.avatar.deform`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from nerf_edu.avatar.deform import (
    INSTA_DISTANCE_THRESHOLD_M,
    TriangleFrames,
    map_directions,
    map_points,
    triangle_frames,
)
from nerf_edu.render.rays import Intrinsics, ray_aabb

__all__ = ["BandGrid", "RaySamples", "march_rays"]

#: The eight children of a cube, as offsets of their integer coordinates.
_CHILDREN = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


class BandGrid(NamedTuple):
    r"""Cubes of side ``cell`` that may hold a point within ``threshold`` of a mesh.

    ``origin`` (3,) float64, corner of cube (0, 0, 0); ``occupied`` (X, Y, Z) bool; ``lo`` /
    ``hi`` (3,) the box of the marked cubes (where rays are marched); ``n_queries`` the
    nearest-triangle queries the build took."""

    origin: Tensor
    cell: float
    occupied: Tensor
    lo: Tensor
    hi: Tensor
    n_queries: int

    @classmethod
    def build(cls, index, vertices, threshold: float = INSTA_DISTANCE_THRESHOLD_M, *,
              cell: float = 0.01, levels: int = 3) -> BandGrid:
        """Mark the cubes of the band of the mesh ``vertices`` (V, 3) around which ``index``
        (``nearest(points) -> (triangle, distance)``) answers, coarse to fine over
        ``levels`` halvings from side ``cell · 2**levels`` (see the module docstring)."""
        if not (threshold > 0 and cell > 0):
            raise ValueError(f"BandGrid.build: 'threshold' and 'cell' must be positive, got "
                             f"{threshold!r} and {cell!r}")
        v = torch.as_tensor(np.asarray(vertices), dtype=torch.float64)
        coarse = cell * 2**levels
        lo = v.min(0).values - threshold - cell
        hi = v.max(0).values + threshold + cell
        n_coarse = torch.ceil((hi - lo) / coarse).long().clamp(min=1)
        shape = n_coarse * 2**levels
        grid = torch.stack(torch.meshgrid(*(torch.arange(int(n)) for n in n_coarse),
                                          indexing="ij"), -1).reshape(-1, 3)
        queries = 0
        for level in range(levels, -1, -1):
            h = cell * 2**level
            centres = lo + (grid.double() + 0.5) * h
            _, dist = index.nearest(centres)
            queries += len(centres)
            grid = grid[dist.cpu() <= threshold + 0.5 * math.sqrt(3.0) * h]
            if level:
                grid = (2 * grid[:, None, :] + _CHILDREN).reshape(-1, 3)
        occupied = torch.zeros(tuple(int(n) for n in shape), dtype=torch.bool)
        occupied[grid[:, 0], grid[:, 1], grid[:, 2]] = True
        if len(grid):
            box_lo = lo + grid.min(0).values.double() * cell
            box_hi = lo + (grid.max(0).values.double() + 1) * cell
        else:
            box_lo, box_hi = lo, lo
        return cls(lo, float(cell), occupied, box_lo, box_hi, int(queries))

    @property
    def nbytes(self) -> int:
        return int(self.occupied.numel())

    def contains(self, points: Tensor) -> Tensor:
        """(N,) bool: True where the point's cube is marked (never False for a point within
        the threshold of the mesh)."""
        occ = self.occupied.to(points.device)
        ijk = torch.floor((points.double() - self.origin.to(points.device)) / self.cell).long()
        size = torch.tensor(occ.shape, device=points.device)
        ok = ((ijk >= 0) & (ijk < size)).all(-1)
        ijk = torch.minimum(ijk.clamp(min=0), size - 1)
        return ok & occ[ijk[:, 0], ijk[:, 1], ijk[:, 2]]

    def pixel_box(self, intrinsics: Intrinsics, c2w: np.ndarray) -> tuple[int, int, int, int]:
        """``(x0, y0, x1, y1)``, the pixels (columns x0..x1-1, rows y0..y1-1) whose rays can
        reach the band's box: the bounding rectangle of its eight projected corners, grown by
        a pixel (the whole image when the camera is inside or beside the box)."""
        w, h = intrinsics.w, intrinsics.h
        lo, hi = self.lo.numpy(), self.hi.numpy()
        if not np.all(hi > lo):
            return 0, 0, 0, 0
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        c2w = np.asarray(c2w, dtype=np.float64)
        cam = (corners - c2w[:3, 3]) @ c2w[:3, :3]  # world -> camera (OpenGL: looks down -z)
        if np.any(cam[:, 2] > -1e-9):
            return 0, 0, w, h
        x = intrinsics.cx + intrinsics.fx * cam[:, 0] / -cam[:, 2]
        y = intrinsics.cy - intrinsics.fy * cam[:, 1] / -cam[:, 2]
        x0, x1 = int(np.clip(np.floor(x.min()) - 1, 0, w)), int(np.clip(np.ceil(x.max()) + 1, 0, w))
        y0, y1 = int(np.clip(np.floor(y.min()) - 1, 0, h)), int(np.clip(np.ceil(y.max()) + 1, 0, h))
        return x0, y0, x1, y1


class RaySamples(NamedTuple):
    r"""The kept samples of a batch of rays, packed ray by ray, front to back.

    ``points`` (S, 3) canonical points p′ (world points when not deformed) where the field is
    evaluated; ``directions`` (S, 3) unit view directions in the same space; ``ray_indices``
    (S,) int64 into the batch's rays; ``t_starts`` / ``t_ends`` (S,) the segment each sample
    stands for (metres along the ray); work counters ``n_rays``, ``n_samples`` (all samples
    on all rays, before any skip), ``n_candidates`` (passed the voxel test and got an exact
    query), ``n_kept`` (S)."""

    points: Tensor
    directions: Tensor
    ray_indices: Tensor
    t_starts: Tensor
    t_ends: Tensor
    n_rays: int
    n_samples: int
    n_candidates: int

    @property
    def n_kept(self) -> int:
        return int(self.points.shape[0])

    @property
    def dropped(self) -> float:
        """Fraction of the samples left out before the field is queried."""
        return 1.0 - self.n_kept / max(self.n_samples, 1)

    @property
    def deltas(self) -> Tensor:
        return self.t_ends - self.t_starts


def march_rays(
    origins: Tensor,
    directions: Tensor,
    index,
    grid: BandGrid,
    vertices: Tensor,
    triangles: Tensor,
    canonical: TriangleFrames | None,
    *,
    n_samples: int = 32,
    threshold: float = INSTA_DISTANCE_THRESHOLD_M,
    jitter: Tensor | None = None,
    occlusion: bool = True,
) -> RaySamples:
    r"""Samples of rays (R, 3) of one frame that lie within ``threshold`` of its mesh.

    Each ray is cut into ``n_samples`` equal segments between where it enters and leaves the
    band's box; segment :math:`i` is sampled at :math:`t_i = t_n + (i + \xi_i)\,\delta`,
    :math:`\delta = (t_f - t_n)/N`, with :math:`\xi_i` = ``jitter`` (R, N) in [0, 1) (stratified
    sampling, as NeRF trains) or 1/2 (segment midpoints, for evaluation). Samples outside the
    marked cubes of ``grid`` are dropped at once, the others get an exact nearest-triangle query
    from ``index`` on the frame's mesh (``vertices`` (V, 3), ``triangles`` (F, 3)), and those
    within ``threshold`` are mapped into the canonical space through the frames of their
    nearest triangle — deformed, from ``vertices``, and ``canonical`` (None: keep world
    coordinates, the static baseline). Float64 throughout; points and directions are
    returned in float32, the field's dtype.

    ``occlusion``: a ray that hits the mesh keeps no segment that starts more than
    ``threshold`` behind its first hit (:meth:`~nerf_edu.avatar.bvh.MeshBVH.first_hit`, the
    same tree cast as a ray): the surface lies within ``threshold`` of the tracked mesh (the
    band's own assumption), so what lies deeper behind the first surface is hidden by it —
    the back of the head, the far side of an ear. The spacing of the samples is unchanged;
    those behind are simply never queried.
    """
    o = origins.to(torch.float64).reshape(-1, 3)
    d = directions.to(torch.float64).reshape(-1, 3)
    device = o.device
    n_rays = o.shape[0]
    near, far, hit = ray_aabb(o, d, grid.lo.to(device), grid.hi.to(device))
    rays = torch.nonzero(hit).flatten()
    delta = (far - near)[rays] / n_samples
    i = torch.arange(n_samples, dtype=torch.float64, device=device)
    xi = 0.5 if jitter is None else jitter.to(device, torch.float64)[rays]
    t0 = near[rays, None] + i * delta[:, None]  # (R', N) segment starts
    t = t0 + xi * delta[:, None]
    visible = torch.ones_like(t, dtype=torch.bool)
    if occlusion and len(rays):  # nothing deeper than threshold behind the first hit is seen
        visible = t0 <= (index.first_hit(o[rays], d[rays]).to(device) + threshold)[:, None]
    p = o[rays, None] + t[..., None] * d[rays, None]
    ray_id = rays[:, None].expand_as(t).reshape(-1)
    flat = p.reshape(-1, 3)
    cand = torch.nonzero(visible.reshape(-1) & grid.contains(flat)).flatten()
    tri, dist = index.nearest(flat[cand])
    keep = dist.to(device) <= threshold
    sel, tri = cand[keep], tri.to(device)[keep]
    pts, ray_k = flat[sel], ray_id[sel]
    dirs = d[ray_k]
    if canonical is not None:
        deformed = triangle_frames(vertices.to(device, torch.float64), triangles[tri])
        canon = TriangleFrames(*(x[tri] for x in canonical))
        local = torch.arange(len(tri), device=device)
        pts = map_points(pts, local, deformed, canon)
        dirs = map_directions(dirs, local, deformed, canon)
    starts = t0.reshape(-1)[sel]
    ends = starts + delta[:, None].expand_as(t).reshape(-1)[sel]
    return RaySamples(pts.float(), dirs.float(), ray_k, starts.float(), ends.float(), n_rays,
                      n_rays * n_samples, int(len(cand)))
