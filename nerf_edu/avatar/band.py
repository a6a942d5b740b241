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
triangle (:mod:`nerf_edu.avatar.deform`: the affine map, or INSTA's blend over the nearest
triangle and its neighbours).

**Occlusion behind the first hit.** A ray that meets the tracked mesh first at
:math:`t_h`, on a triangle of unit normal :math:`\hat{\mathbf n}`, cannot see far behind it.
How far? The true surface lies within :math:`\epsilon` of the mesh (the band's own
assumption). Near the hit, take the mesh to be the plane of the hit triangle: the true surface
then lies in the slab :math:`|\hat{\mathbf n}\cdot(\mathbf x - \mathbf x_h)| \le \epsilon`
and separates its two faces (what lies more than :math:`\epsilon` in front of the mesh is
outside the head, what lies more than :math:`\epsilon` behind it inside). Along the ray the
height over the plane changes at the rate :math:`|\hat{\mathbf d}\cdot\hat{\mathbf n}| =
\sin\theta`, :math:`\theta` the angle between the ray and the plane, so the ray leaves the
slab at

.. math:: t_h + \frac{\epsilon}{\sin\theta}

and has crossed the true surface by then; nothing behind that is seen. :func:`march_rays`
keeps the segments that start before
:math:`t_h + \epsilon / \max(\sin\theta, \sin\theta_{\min})`
(:func:`occlusion_bound`; the floor :data:`MIN_GRAZING_SIN` = sin 1° keeps the bound finite,
and a bound past the ray's far end skips nothing). Head-on (:math:`\theta` = 90°) that is
:math:`t_h + \epsilon`; at 5° it is :math:`t_h + 11.5\,\epsilon`. A flat
:math:`t_h + \epsilon` is right only head-on: at grazing incidence a surface
:math:`\epsilon/2` below the mesh is met :math:`\epsilon/(2\sin\theta)` behind the hit,
and a flat cut drops it.

What the bound does not cover is the plane itself. On a convex patch — most of a head — the
mesh curves away below the tangent plane: over the reach :math:`L = \epsilon/\sin\theta`
along the ray a surface of radius of curvature :math:`R` falls about :math:`L^2/2R` below the
plane, so a point the plane puts :math:`\epsilon` deep is only about
:math:`\epsilon\,(1 - \epsilon/(2R\sin^2\theta))` inside the mesh. The bound is close
while :math:`\sin^2\theta \gg \epsilon/2R` (:math:`\sin\theta \gg 0.4` for
:math:`\epsilon` = 2.5 cm, :math:`R` = 8 cm) and too short for rays that graze a silhouette;
such a ray can pass the true surface by altogether, and a surface behind it that is also
within :math:`\epsilon` of the mesh (an ear behind a cheek) is then skipped wrongly. A surface
that curves back within :math:`\epsilon` — an ear's rim, the lips, an eyelid — can be crossed
and left again inside the slab, with the same effect. On a concave patch the mesh curves up
towards the ray and the true surface is met sooner: there the bound is conservative.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from nerf_edu.avatar.deform import (
    DEFORMATIONS,
    INSTA_DISTANCE_THRESHOLD_M,
    SimilarityFrames,
    TriangleFrames,
    blend_matrices,
    blend_triangles,
    insta_frames,
    map_directions,
    map_directions_insta,
    map_points,
    map_points_insta,
    triangle_frames,
)
from nerf_edu.render.rays import Intrinsics, ray_aabb

__all__ = ["MIN_GRAZING_SIN", "BandGrid", "RaySamples", "march_rays", "occlusion_bound"]

#: The floor of :math:`\sin\theta` in the occlusion bound :math:`t_h + \epsilon/\sin\theta`:
#: sin 1°, so that a ray along the hit triangle's plane gets a finite bound (57 ε).
MIN_GRAZING_SIN = math.sin(math.radians(1.0))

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


def occlusion_bound(t_hit: Tensor, hit_triangle: Tensor, directions: Tensor,
                    vertices: Tensor, triangles: Tensor,
                    threshold: float = INSTA_DISTANCE_THRESHOLD_M, *,
                    min_sin: float = MIN_GRAZING_SIN) -> Tensor:
    r"""(R,) the farthest :math:`t` along each ray at which it can still see a surface within
    ``threshold`` of the mesh (see the module docstring):

    .. math::

        t_h + \frac{\epsilon}{\lVert\mathbf d\rVert\,\max(\sin\theta,\ \sin\theta_{\min})},
        \qquad \sin\theta = \frac{|\mathbf d\cdot\hat{\mathbf n}|}{\lVert\mathbf d\rVert},

    ``t_hit`` (R,) and ``hit_triangle`` (R,) the first hit of the rays ``directions`` (R, 3)
    on the mesh ``vertices`` (V, 3), ``triangles`` (F, 3)
    (:meth:`~nerf_edu.avatar.bvh.MeshBVH.first_hit_triangle`; :math:`t` in units of
    :math:`\lVert\mathbf d\rVert`), ``threshold`` :math:`\epsilon` (metres), ``min_sin``
    :math:`\sin\theta_{\min}`. ``inf`` for rays that miss (triangle −1). Never below the flat
    :math:`t_h + \epsilon/\lVert\mathbf d\rVert`: :math:`\sin\theta` is clamped to at most 1.

    >>> v = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    >>> d = torch.tensor([[0.0, 0.6, -0.8], [0.0, 0.0, -1.0]], dtype=torch.float64)
    >>> occlusion_bound(torch.tensor([1.0, 1.0], dtype=torch.float64), torch.tensor([0, -1]),
    ...                 d, v, torch.tensor([[0, 1, 2]]), 0.02).tolist()   # 1 + 0.02 / 0.8
    [1.025, inf]
    """
    if not (threshold > 0 and 0 < min_sin <= 1):
        raise ValueError(f"occlusion_bound: 'threshold' must be positive and 'min_sin' in (0, 1], "
                         f"got {threshold!r} and {min_sin!r}")
    t_hit = torch.as_tensor(t_hit)
    bound = torch.full_like(t_hit, math.inf)
    hit = (hit_triangle >= 0) & torch.isfinite(t_hit)
    if bool(hit.any()):
        tri = triangles.to(t_hit.device)[hit_triangle[hit]]
        v = vertices.to(t_hit.device, t_hit.dtype)
        normal = torch.linalg.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
        d = directions[hit].to(t_hit.dtype)
        length = normal.norm(dim=-1) * d.norm(dim=-1)
        sin = torch.where(length > 0, (d * normal).sum(-1).abs() / length.clamp(min=1e-300),
                          torch.zeros_like(length))
        bound[hit] = t_hit[hit] + threshold / (sin.clamp(min=min_sin, max=1.0)
                                               * d.norm(dim=-1))
    return bound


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
    deformation: str = "affine",
    adjacency: Tensor | None = None,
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
    coordinates, the static baseline). ``deformation`` (one of
    :data:`~nerf_edu.avatar.deform.DEFORMATIONS`) picks the map: ``"affine"``, through the
    nearest triangle's affine frame (``canonical`` a
    :class:`~nerf_edu.avatar.deform.TriangleFrames`), or ``"insta"``, INSTA's blend of the
    similarity frames of the nearest triangle and its neighbours (``canonical`` the
    :class:`~nerf_edu.avatar.deform.SimilarityFrames` of
    :func:`~nerf_edu.avatar.deform.insta_frames` on the canonical mesh, ``adjacency`` (F, 3)
    from :func:`~nerf_edu.avatar.deform.triangle_adjacency`). Float64 throughout; points and
    directions are returned in float32, the field's dtype.

    ``occlusion``: a ray that hits the mesh keeps no segment that starts beyond
    :math:`t_h + \epsilon/\max(\sin\theta, \sin\theta_{\min})`, with :math:`t_h` its first
    hit (:meth:`~nerf_edu.avatar.bvh.MeshBVH.first_hit_triangle`, the same tree cast as a ray)
    and :math:`\theta` the angle between the ray and the hit triangle's plane
    (:func:`occlusion_bound`): the surface lies within ``threshold`` of the tracked mesh (the
    band's own assumption), so a ray has crossed it once it is ``threshold`` deep behind the
    hit triangle's plane, :math:`\epsilon/\sin\theta` along the ray; what lies behind is
    hidden — the back of the head, the far side of an ear. The module docstring derives the
    bound and says where the plane it assumes is not enough (rays grazing a convex
    silhouette). The spacing of the samples is unchanged; those behind are simply never
    queried.
    """
    if deformation not in DEFORMATIONS:
        raise ValueError(f"march_rays: 'deformation' must be one of {DEFORMATIONS}, got "
                         f"{deformation!r}; use one of those")
    insta = canonical is not None and deformation == "insta"
    if insta and (not isinstance(canonical, SimilarityFrames) or adjacency is None):
        raise ValueError("march_rays: deformation 'insta' needs 'canonical' = insta_frames("
                         "canonical vertices, triangles) and 'adjacency' = "
                         "triangle_adjacency(triangles); pass both")
    if canonical is not None and not insta and not isinstance(canonical, TriangleFrames):
        raise ValueError("march_rays: deformation 'affine' needs 'canonical' = "
                         "triangle_frames(canonical vertices, triangles); pass that")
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
    if occlusion and len(rays):  # nothing is seen once the ray is threshold deep behind the hit
        t_hit, hit_tri = index.first_hit_triangle(o[rays], d[rays])
        bound = occlusion_bound(t_hit.to(device, torch.float64), hit_tri.to(device), d[rays],
                                vertices.to(device, torch.float64), triangles.to(device),
                                threshold)
        visible = t0 <= bound[:, None]
    p = o[rays, None] + t[..., None] * d[rays, None]
    ray_id = rays[:, None].expand_as(t).reshape(-1)
    flat = p.reshape(-1, 3)
    cand = torch.nonzero(visible.reshape(-1) & grid.contains(flat)).flatten()
    tri, dist = index.nearest(flat[cand])
    keep = dist.to(device) <= threshold
    sel, tri = cand[keep], tri.to(device)[keep]
    pts, ray_k = flat[sel], ray_id[sel]
    dirs = d[ray_k]
    if insta:  # frames of the blended triangles only, each once
        ids = blend_triangles(tri, adjacency.to(device))
        used, inverse = torch.unique(ids.clamp(min=0), return_inverse=True)
        local = torch.where(ids < 0, -1, inverse)
        canon = SimilarityFrames(*(x[used] for x in canonical))
        deformed = insta_frames(vertices.to(device, torch.float64), triangles[used],
                                canonical_area=canon.area)
        blend = blend_matrices(pts, local, deformed, canon)
        dirs = map_directions_insta(dirs, pts, local, deformed, canon, matrices=blend)
        pts = map_points_insta(pts, local, deformed, canon, matrices=blend)
    elif canonical is not None:
        deformed = triangle_frames(vertices.to(device, torch.float64), triangles[tri])
        canon = TriangleFrames(*(x[tri] for x in canonical))
        local = torch.arange(len(tri), device=device)
        pts = map_points(pts, local, deformed, canon)
        dirs = map_directions(dirs, local, deformed, canon)
    starts = t0.reshape(-1)[sel]
    ends = starts + delta[:, None].expand_as(t).reshape(-1)[sel]
    return RaySamples(pts.float(), dirs.float(), ray_k, starts.float(), ends.float(), n_rays,
                      n_rays * n_samples, int(len(cand)))
