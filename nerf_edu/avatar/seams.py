r"""Seams of the deformation: where the map into the canonical space jumps.

Both maps of :mod:`nerf_edu.avatar.deform` send a sample :math:`\mathbf p` near the tracked
mesh to the canonical space through *its nearest triangle* :math:`t(\mathbf p)` — the affine
map through that triangle's frame, INSTA's through a blend over that triangle and its edge
neighbours. The nearest triangle partitions space into regions (the slab over each face, the
wedge around each edge, the cone around each vertex), and on the boundary between the regions
of two triangles :math:`A` and :math:`B` the map switches from :math:`\Phi_A` to
:math:`\Phi_B`. Where the two disagree, :math:`\Phi` jumps there, and a step :math:`\delta`
across the boundary moves the canonical point by the jump
:math:`\lVert\Phi_A(\mathbf p) - \Phi_B(\mathbf p)\rVert`, however small :math:`\delta` is:
a **seam**, a surface in space on which two neighbouring samples of one ray are sent to two
distant canonical points, so that the field, continuous in the canonical space, shows the
mesh's edges as cracks or creases.

The affine map is exact on the mesh: on the surface two neighbours' maps agree on their shared
edge, and there is no seam. Off the surface each carries the sample's height along its own
normal and its own in-plane stretch, so the jump grows with the distance from the mesh and
with how differently :math:`A` and :math:`B` deform. INSTA's blend keeps two of its four
triangles (:math:`A` and :math:`B` themselves) across the edge between them and swaps the
other two, so where the triangles move nearly rigidly its jump is a small part of the affine
map's (a pair of triangles folded about their edge: a few per cent). But a similarity frame
cannot follow a stretch or a shear, so where the mesh stretches the blended map is not exact
on the triangles and jumps *on the surface* too, where the affine map is continuous; and its
linear blend of rotations depends on the triangles' vertex order
(:func:`~nerf_edu.avatar.deform.blend_matrices`). Which map has the larger seams depends on
the deformation: measure it on the meshes at hand.

:func:`seam_statistics` measures it. For samples :math:`\mathbf p` and random unit steps
:math:`\mathbf u` it records the **jump ratio**

.. math::

    r = \frac{\lVert\Phi(\mathbf p + \delta\mathbf u) - \Phi(\mathbf p)\rVert}{\delta} .

Where :math:`\Phi` is smooth, :math:`r \to \lVert J\mathbf u\rVert`, the local stretch of the
deformation — near 1 for a face; a step across a seam gives :math:`r \approx`
jump / :math:`\delta`, far above it. Only steps that cross a region boundary can see a seam, a
fraction proportional to :math:`\delta`; so the statistics depend on :math:`\delta`, and two
maps are compared at the same :math:`\delta` and the same samples.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from nerf_edu.avatar.bvh import make_bvh
from nerf_edu.avatar.deform import (
    DEFORMATIONS,
    INSTA_DISTANCE_THRESHOLD_M,
    blend_triangles,
    insta_frames,
    map_points,
    map_points_insta,
    triangle_adjacency,
    triangle_frames,
)
from nerf_edu.avatar.nearest import check_mesh_arrays

__all__ = ["canonical_map", "sample_near_surface", "seam_statistics"]


def sample_near_surface(vertices, triangles, n: int, *,
                        height: float = INSTA_DISTANCE_THRESHOLD_M,
                        seed: int = 0) -> np.ndarray:
    r"""``n`` points (n, 3) float64 near a mesh: a uniform point of the surface (a triangle
    drawn with probability proportional to its area, uniform barycentric coordinates) moved
    along that triangle's unit normal by :math:`h \sim U[-\text{height}, \text{height}]`.

    >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> p = sample_near_surface(v, [[0, 1, 2]], 100, height=0.01)
    >>> bool((np.abs(p[:, 2]) <= 0.01).all() and (p[:, :2].sum(1) <= 1).all())
    True
    """
    v, f = check_mesh_arrays("sample_near_surface", vertices, triangles)
    if not height >= 0:
        raise ValueError(f"sample_near_surface: 'height' must be >= 0 (metres), got {height!r}")
    rng = np.random.default_rng(seed)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    tri = rng.choice(len(f), size=int(n), p=area / area.sum())
    w = rng.dirichlet([1.0, 1.0, 1.0], size=int(n))
    normal = cross[tri] / area[tri, None]
    h = rng.uniform(-height, height, size=(int(n), 1))
    return w[:, :1] * a[tri] + w[:, 1:2] * b[tri] + w[:, 2:] * c[tri] + h * normal


def canonical_map(points, vertices_deformed, vertices_canonical, triangles, *,
                  deformation: str = "affine", index=None,
                  adjacency: np.ndarray | None = None) -> tuple[Tensor, Tensor]:
    r"""``(p′ (N, 3) float64, nearest triangle (N,))``: points (N, 3) near the deformed mesh
    mapped into the canonical space by ``deformation`` (one of
    :data:`~nerf_edu.avatar.deform.DEFORMATIONS`: the affine map
    :math:`a' + M'M^{-1}(\mathbf p - a)` of the nearest triangle, or INSTA's blend
    :math:`\bar M'\bar M^{-1}`), every point mapped, however far. ``index`` the deformed mesh's
    nearest-triangle index (:func:`~nerf_edu.avatar.bvh.make_bvh`, built here when None);
    ``adjacency`` (:func:`~nerf_edu.avatar.deform.triangle_adjacency`, computed when None).

    >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    >>> p, tri = canonical_map([[0.25, 0.25, 0.1]], v, 2 * v, [[0, 1, 2]])
    >>> p.tolist(), tri.tolist()     # affine: in-plane doubled, the height kept
    ([[0.5, 0.5, 0.1]], [0])
    """
    if deformation not in DEFORMATIONS:
        raise ValueError(f"canonical_map: 'deformation' must be one of {DEFORMATIONS}, got "
                         f"{deformation!r}; use one of those")
    v_d, f = check_mesh_arrays("canonical_map", vertices_deformed, triangles)
    v_c, _ = check_mesh_arrays("canonical_map", vertices_canonical, triangles)
    if v_c.shape != v_d.shape:
        raise ValueError(f"canonical_map: 'vertices_canonical' must have the deformed mesh's "
                         f"shape {v_d.shape}, got {v_c.shape}; pass the same topology")
    p = torch.as_tensor(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    index = make_bvh(v_d, f) if index is None else index
    tri, _ = index.nearest(p)
    tri = tri.to(torch.long)
    t = torch.from_numpy(f)
    if deformation == "affine":
        return map_points(p, tri, triangle_frames(torch.from_numpy(v_d), t),
                          triangle_frames(torch.from_numpy(v_c), t)), tri
    adjacency = triangle_adjacency(f) if adjacency is None else adjacency
    canonical = insta_frames(torch.from_numpy(v_c), t)
    deformed = insta_frames(torch.from_numpy(v_d), t, canonical_area=canonical.area)
    return map_points_insta(p, blend_triangles(tri, adjacency), deformed, canonical), tri


def seam_statistics(vertices_deformed, vertices_canonical, triangles, points, *,
                    deformation: str, delta: float = 1e-4, seam_ratio: float = 2.0,
                    seed: int = 0, index=None, adjacency: np.ndarray | None = None) -> dict:
    r"""How much the map ``deformation`` jumps near a mesh (see the module docstring): for
    each of ``points`` (N, 3) (e.g. :func:`sample_near_surface`) a random unit step
    :math:`\mathbf u` (from ``seed``) of length ``delta`` (metres) and the jump ratio
    :math:`r = \lVert\Phi(\mathbf p+\delta\mathbf u)-\Phi(\mathbf p)\rVert/\delta`.

    Returns a JSON-able dict: ``deformation``, ``n``, ``delta``; ``median``, ``p99``, ``max``
    of :math:`r`; ``above``, the fraction of steps with :math:`r >` ``seam_ratio`` (2: twice
    a face's local stretch of about 1); ``crossed``, the fraction of steps whose two ends have
    different nearest triangles (only those can see a seam), and ``crossed_median`` /
    ``crossed_p99``, :math:`r` over those steps (NaN if none).

    >>> import trimesh
    >>> s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    >>> p = sample_near_surface(s.vertices, s.faces, 200, height=0.01)
    >>> rigid = seam_statistics(s.vertices + 1.0, s.vertices, s.faces, p + 1.0,
    ...                         deformation="insta")
    >>> round(rigid["max"], 6)      # a translated mesh: Φ is a translation, no seam
    1.0
    """
    if not (delta > 0 and seam_ratio > 0):
        raise ValueError(f"seam_statistics: 'delta' and 'seam_ratio' must be positive, got "
                         f"{delta!r} and {seam_ratio!r}")
    v_d, f = check_mesh_arrays("seam_statistics", vertices_deformed, triangles)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    u = rng.normal(size=p.shape)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    index = make_bvh(v_d, f) if index is None else index
    adjacency = (triangle_adjacency(f) if adjacency is None and deformation == "insta"
                 else adjacency)
    kw = dict(deformation=deformation, index=index, adjacency=adjacency)
    a, tri_a = canonical_map(p, v_d, vertices_canonical, f, **kw)
    b, tri_b = canonical_map(p + delta * u, v_d, vertices_canonical, f, **kw)
    ratio = ((b - a).norm(dim=-1) / delta).numpy()
    crossed = (tri_a != tri_b).numpy()

    def stat(x: np.ndarray, q: float) -> float:
        return float(np.quantile(x, q)) if len(x) else float("nan")

    return {"deformation": deformation, "n": int(len(p)), "delta": float(delta),
            "median": stat(ratio, 0.5), "p99": stat(ratio, 0.99),
            "max": float(ratio.max()) if len(ratio) else float("nan"),
            "above": float((ratio > seam_ratio).mean()) if len(ratio) else 0.0,
            "seam_ratio": float(seam_ratio),
            "crossed": float(crossed.mean()) if len(ratio) else 0.0,
            "crossed_median": stat(ratio[crossed], 0.5),
            "crossed_p99": stat(ratio[crossed], 0.99)}
