"""Tracked-mesh deformation: per-triangle frames and the map into the canonical space.

INSTA maps a sample :math:`\\mathbf p` near the tracked (deformed) mesh of a frame into the
canonical space through the frame of its nearest triangle. For triangle :math:`(a, b, c)` the
**affine frame** has origin :math:`a` (a vertex) and axes

.. math::

    M = \\bigl[\\,\\mathbf e_1 \\;\\; \\mathbf e_2 \\;\\; \\hat{\\mathbf n}\\,\\bigr],\\qquad
    \\mathbf e_1 = b - a,\\quad \\mathbf e_2 = c - a,\\quad
    \\hat{\\mathbf n} = \\frac{\\mathbf e_1 \\times \\mathbf e_2}
    {\\lVert\\mathbf e_1\\times\\mathbf e_2\\rVert},

so :math:`\\mathbf p = a + M(u, v, h)^\\top` in local coordinates :math:`(u, v)` (barycentric
within the triangle) and :math:`h` (signed distance along the unit normal, metres). The
canonical point is the same local coordinates read in the canonical triangle's frame:

.. math::

    \\mathbf p' = a' + M' M^{-1}(\\mathbf p - a).

Because :math:`\\mathbf e_1, \\mathbf e_2` carry the triangle's scale and shear, every vertex
and every interior point maps *exactly* to its canonical counterpart; because
:math:`\\hat{\\mathbf n}` is unit in both frames, a point at height :math:`h` above the
deformed triangle lands at height :math:`h` above the canonical one.

View directions are rotated, not sheared: with the orthonormal frame
:math:`T = [\\hat{\\mathbf t}, \\hat{\\mathbf b}, \\hat{\\mathbf n}]`,
:math:`\\hat{\\mathbf t} = \\mathbf e_1/\\lVert\\mathbf e_1\\rVert`,
:math:`\\hat{\\mathbf b} = \\hat{\\mathbf n}\\times\\hat{\\mathbf t}` (tangent, bitangent,
normal), the direction :math:`\\mathbf d` maps to :math:`\\mathbf d' = T' T^\\top \\mathbf d`,
a rotation, so unit directions stay unit.

**INSTA's blended map** (``"insta"`` in :data:`DEFORMATIONS`, beside ``"affine"``). INSTA's
released code gives every triangle a *similarity* frame, the 4×4 matrix

.. math::

    M = \\begin{bmatrix} s\\,R & a \\\\ 0 & 1 \\end{bmatrix},\\qquad
    R = \\bigl[\\,\\hat{\\mathbf t} \\;\\; \\hat{\\mathbf b} \\;\\; \\hat{\\mathbf n}\\,\\bigr],

orthonormal (tangent, bitangent, normal), with origin :math:`a` and one uniform scale
:math:`s` (:func:`insta_frames`), and maps a sample through a *blend* of the frames of its
nearest triangle and of that triangle's (up to) three edge neighbours
(:func:`triangle_adjacency`), weighted by the distance from the sample to their centroids
(:func:`blend_weights`):

.. math::

    \\bar M = \\sum_i w_i M_i,\\qquad
    \\begin{pmatrix}\\mathbf p' \\\\ 1\\end{pmatrix} = \\bar M'\\,\\bar M^{-1}
    \\begin{pmatrix}\\mathbf p \\\\ 1\\end{pmatrix}

(:func:`blend_matrices`, :func:`map_points_insta`, :func:`map_directions_insta`). A
similarity frame cannot follow a triangle's shear or anisotropic stretch, so unlike the
affine map this one is not exact on the triangles of a non-rigidly deformed mesh; it is exact
*everywhere* for a mesh moved by a similarity (rotation, uniform scale, translation), and the
blend makes the map jump less where the nearest triangle changes
(:mod:`nerf_edu.avatar.seams` measures by how much).

Samples farther from the mesh than a threshold — INSTA uses 2.5 cm at head scale,
:data:`INSTA_DISTANCE_THRESHOLD_M` — cannot belong to the head and are dropped before the
field is queried (:func:`drop_far_samples`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "DEFORMATIONS",
    "INSTA_BLEND_K",
    "INSTA_DISTANCE_THRESHOLD_M",
    "CanonicalSamples",
    "SimilarityFrames",
    "TriangleFrames",
    "blend_matrices",
    "blend_triangles",
    "blend_weights",
    "drop_far_samples",
    "insta_frames",
    "map_directions",
    "map_directions_insta",
    "map_points",
    "map_points_insta",
    "to_canonical",
    "triangle_adjacency",
    "triangle_frames",
]

#: INSTA's distance threshold for samples around the tracked mesh: 2.5 cm, in metres.
INSTA_DISTANCE_THRESHOLD_M = 0.025

#: The maps into the canonical space: ``affine``, through the nearest triangle's affine frame
#: (:func:`map_points`); ``insta``, INSTA's blend of similarity frames (:func:`map_points_insta`).
DEFORMATIONS = ("affine", "insta")

#: INSTA's blend rates :math:`k` (per metre) for the nearest triangle and for its neighbours:
#: :math:`w_i \propto e^{-k_i\lVert c_i - p\rVert}`.
INSTA_BLEND_K = (1.0, 4.0)


class TriangleFrames(NamedTuple):
    """Per-triangle frames of one mesh (F triangles): ``origin`` (F, 3) = vertex a;
    ``affine`` (F, 3, 3) = [e1 e2 n̂] as columns; ``affine_inv`` (F, 3, 3) its inverse;
    ``rotation`` (F, 3, 3) = [t̂ b̂ n̂] as columns (orthonormal, det +1)."""

    origin: Tensor
    affine: Tensor
    affine_inv: Tensor
    rotation: Tensor


def _corners(name: str, vertices, triangles, dtype: torch.dtype | None
             ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Corners ``a, b, c`` (F, 3) of every triangle, :math:`(b-a)\\times(c-a)` (F, 3) and its
    length (twice the area, (F,)), checked: shapes, and no degenerate (zero-area) triangle."""
    v = torch.as_tensor(vertices)
    if not v.is_floating_point():
        v = v.to(torch.get_default_dtype())
    if dtype is not None:
        v = v.to(dtype)
    t = torch.as_tensor(triangles, dtype=torch.long, device=v.device)
    if v.ndim != 2 or v.shape[-1] != 3 or t.ndim != 2 or t.shape[-1] != 3:
        raise ValueError(f"{name}: 'vertices' must be (V, 3) and 'triangles' (F, 3), "
                         f"got {tuple(v.shape)} and {tuple(t.shape)}")
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    e1, e2 = b - a, c - a
    cross = torch.linalg.cross(e1, e2)
    area2 = cross.norm(dim=-1)
    scale = torch.maximum(e1.norm(dim=-1), e2.norm(dim=-1)) ** 2
    degenerate = area2 <= torch.finfo(v.dtype).eps * 16 * scale
    if bool(degenerate.any()):
        ids = torch.nonzero(degenerate).flatten()[:5].tolist()
        raise ValueError(f"{name}: {int(degenerate.sum())} degenerate (zero-area) "
                         f"triangles, e.g. {ids}; remove them from 'triangles' (their frame "
                         f"has no inverse)")
    return a, b, c, cross, area2


def triangle_frames(vertices: Tensor | np.ndarray, triangles: Tensor | np.ndarray,
                    *, dtype: torch.dtype | None = None) -> TriangleFrames:
    """Affine and orthonormal frames of every triangle.

    ``vertices`` (V, 3), ``triangles`` (F, 3) int. Fails with a ValueError naming the
    degenerate (zero-area) triangles, whose frames are not invertible.

    >>> v = torch.tensor([[0., 0, 0], [2, 0, 0], [0, 1, 0]])
    >>> f = triangle_frames(v, torch.tensor([[0, 1, 2]]))
    >>> f.affine[0].tolist()
    [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    """
    a, b, c, cross, area2 = _corners("triangle_frames", vertices, triangles, dtype)
    e1, e2 = b - a, c - a
    n = cross / area2[:, None]
    affine = torch.stack([e1, e2, n], dim=-1)
    tangent = e1 / e1.norm(dim=-1, keepdim=True)
    bitangent = torch.linalg.cross(n, tangent)
    rotation = torch.stack([tangent, bitangent, n], dim=-1)
    return TriangleFrames(a, affine, torch.linalg.inv(affine), rotation)


def map_points(points: Tensor, triangle: Tensor, deformed: TriangleFrames,
               canonical: TriangleFrames) -> Tensor:
    """:math:`\\mathbf p' = a' + M'M^{-1}(\\mathbf p - a)` through triangle ``triangle``.

    ``points`` (..., 3), ``triangle`` (...,) int ids into the frames' F triangles.

    >>> v = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    >>> t = torch.tensor([[0, 1, 2]])
    >>> d, c = triangle_frames(v, t), triangle_frames(2 * v + 1, t)
    >>> p = torch.tensor([[0.25, 0.25, 0.1]], dtype=torch.float64)
    >>> map_points(p, torch.tensor([0]), d, c).tolist()
    [[1.5, 1.5, 1.1]]
    """
    local = (deformed.affine_inv[triangle] @ (points - deformed.origin[triangle])[..., None])
    return canonical.origin[triangle] + (canonical.affine[triangle] @ local)[..., 0]


def map_directions(directions: Tensor, triangle: Tensor, deformed: TriangleFrames,
                   canonical: TriangleFrames) -> Tensor:
    """:math:`\\mathbf d' = T'T^\\top\\mathbf d`: directions (..., 3) rotated from the deformed
    to the canonical frame of triangle ``triangle`` (...,)."""
    local = deformed.rotation[triangle].transpose(-1, -2) @ directions[..., None]
    return (canonical.rotation[triangle] @ local)[..., 0]


# --------------------------------------------------------------------------------------------
# INSTA's map: similarity frames, blended over the nearest triangle and its neighbours
# --------------------------------------------------------------------------------------------


def triangle_adjacency(triangles: Tensor | np.ndarray) -> np.ndarray:
    r"""The (up to) three triangles that share an edge with each triangle: (F, 3) int64.

    Column :math:`k` of row :math:`f` is the other triangle on edge
    :math:`(t_{f,k},\, t_{f,k+1 \bmod 3})` of triangle :math:`f`, or −1 where there is none —
    a boundary edge (an open neck, an eye hole), or a non-manifold edge, shared by more than
    two triangles, which has no single neighbour. One sort of the 3F edge keys
    :math:`\min(i,j)\,V + \max(i,j)`; equal keys are the two sides of an edge. Depends on the
    topology only: compute it once per mesh sequence.

    >>> triangle_adjacency(np.array([[0, 1, 2], [2, 1, 3]])).tolist()
    [[-1, 1, -1], [0, -1, -1]]
    """
    t = np.asarray(triangles, dtype=np.int64)
    if t.ndim != 2 or t.shape[-1] != 3 or (t.size and t.min() < 0):
        raise ValueError(f"triangle_adjacency: 'triangles' must be (F, 3) non-negative vertex "
                         f"ids, got shape {t.shape}")
    n_f = len(t)
    if n_f == 0:
        return np.zeros((0, 3), dtype=np.int64)
    following = np.roll(t, -1, axis=1)
    key = (np.minimum(t, following) * (int(t.max()) + 1) + np.maximum(t, following)).reshape(-1)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    start = np.r_[True, sorted_key[1:] != sorted_key[:-1]]
    group = np.cumsum(start) - 1
    size = np.bincount(group)[group]
    first = np.nonzero(start & (size == 2))[0]  # an edge with exactly two sides
    out = np.full(3 * n_f, -1, dtype=np.int64)
    one, other = order[first], order[first + 1]
    out[one], out[other] = other // 3, one // 3
    return out.reshape(n_f, 3)


class SimilarityFrames(NamedTuple):
    r"""Per-triangle similarity frames of one mesh (F triangles), INSTA's
    :math:`M = \begin{bmatrix} sR & a \\ 0 & 1\end{bmatrix}` (:attr:`matrix`): ``origin``
    (F, 3) = vertex a; ``rotation`` (F, 3, 3) = [t̂ b̂ n̂] as columns (orthonormal, det +1);
    ``scale`` (F,) = s; ``centroid`` (F, 3), where the blend measures its distances; ``area``
    (F,) of each triangle."""

    origin: Tensor
    rotation: Tensor
    scale: Tensor
    centroid: Tensor
    area: Tensor

    @property
    def matrix(self) -> Tensor:
        """(F, 4, 4): :math:`[[sR, a], [0, 1]]`."""
        m = torch.zeros(*self.origin.shape[:-1], 4, 4, dtype=self.origin.dtype,
                        device=self.origin.device)
        m[..., :3, :3] = self.rotation * self.scale[..., None, None]
        m[..., :3, 3] = self.origin
        m[..., 3, 3] = 1.0
        return m


def insta_frames(vertices: Tensor | np.ndarray, triangles: Tensor | np.ndarray, *,
                 canonical_area: Tensor | np.ndarray | None = None,
                 dtype: torch.dtype | None = None) -> SimilarityFrames:
    r"""INSTA's similarity frame of every triangle :math:`(a, b, c)`:

    .. math::

        \hat{\mathbf n} = \frac{(b-a)\times(c-a)}{\lVert(b-a)\times(c-a)\rVert},\quad
        \hat{\mathbf b} = \frac{(b-a)\times\hat{\mathbf n}}{\lVert b-a\rVert},\quad
        \hat{\mathbf t} = \hat{\mathbf b}\times\hat{\mathbf n},\qquad
        s = \sqrt{A / A'} ,

    :math:`R = [\hat{\mathbf t}\;\hat{\mathbf b}\;\hat{\mathbf n}]` (right-handed; the tangent
    is :math:`-(b-a)/\lVert b-a\rVert`, in the triangle's plane), origin :math:`a`, and
    :math:`A`, :math:`A'` the triangle's area here and in the canonical mesh
    (``canonical_area`` (F,); None: these *are* the canonical frames, :math:`s = 1`).

    The scale is a **length** ratio. INSTA's released code uses the area ratio :math:`A/A'`
    itself, which is dimensionally an area: a mesh scaled by :math:`\sigma` would get
    :math:`s = \sigma^2` and every offset from a triangle would map to :math:`1/\sigma` of its
    canonical length. With :math:`s = \sqrt{A/A'}` the frames of a mesh moved by a similarity
    :math:`S` (rotation :math:`Q`, uniform scale :math:`\sigma`, translation) are exactly
    :math:`S M'`, so the blended map of :func:`map_points_insta` is :math:`S^{-1}` everywhere.

    ``vertices`` (V, 3), ``triangles`` (F, 3) int; the same ValueError as
    :func:`triangle_frames` for degenerate triangles.

    >>> v = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    >>> t = torch.tensor([[0, 1, 2]])
    >>> f = insta_frames(v, t)
    >>> f.rotation[0].tolist(), f.scale.tolist(), f.area.tolist()
    ([[-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]], [1.0], [0.5])
    >>> insta_frames(3 * v, t, canonical_area=f.area).scale.tolist()
    [3.0]
    """
    a, b, c, cross, area2 = _corners("insta_frames", vertices, triangles, dtype)
    e1 = b - a
    n = cross / area2[:, None]
    bitangent = torch.linalg.cross(e1, n) / e1.norm(dim=-1, keepdim=True)
    tangent = torch.linalg.cross(bitangent, n)
    tangent = tangent / tangent.norm(dim=-1, keepdim=True)
    area = area2 / 2
    if canonical_area is None:
        scale = torch.ones_like(area)
    else:
        ref = torch.as_tensor(canonical_area, dtype=area.dtype, device=area.device)
        if ref.shape != area.shape or not bool((ref > 0).all()):
            raise ValueError(f"insta_frames: 'canonical_area' must be ({len(area)},) positive "
                             f"areas of the canonical triangles, got shape {tuple(ref.shape)}; "
                             f"pass insta_frames(canonical vertices, triangles).area")
        scale = torch.sqrt(area / ref)
    return SimilarityFrames(a, torch.stack([tangent, bitangent, n], dim=-1), scale,
                            (a + b + c) / 3, area)


def blend_triangles(triangle: Tensor, adjacency: Tensor | np.ndarray) -> Tensor:
    """The triangles of each sample's blend: (..., 4) int64, its nearest triangle ``triangle``
    (...,) and that triangle's three neighbours from ``adjacency`` (F, 3)
    (:func:`triangle_adjacency`), −1 where there is none.

    >>> adj = triangle_adjacency(np.array([[0, 1, 2], [2, 1, 3]]))
    >>> blend_triangles(torch.tensor([0, 1]), adj).tolist()
    [[0, -1, 1, -1], [1, 0, -1, -1]]
    """
    tri = torch.as_tensor(triangle, dtype=torch.long)
    adj = torch.as_tensor(adjacency, dtype=torch.long, device=tri.device)
    if adj.ndim != 2 or adj.shape[-1] != 3:
        raise ValueError(f"blend_triangles: 'adjacency' must be (F, 3), got {tuple(adj.shape)}; "
                         f"pass triangle_adjacency(triangles)")
    return torch.cat([tri[..., None], adj[tri]], dim=-1)


def blend_weights(points: Tensor, ids: Tensor, centroid: Tensor, *,
                  k: tuple[float, float] = INSTA_BLEND_K) -> Tensor:
    r"""INSTA's blend weights (..., 4), summing to 1 over each sample's triangles ``ids``
    (..., 4) (:func:`blend_triangles`; weight 0 where the id is −1):

    .. math::

        w_i = \frac{e^{-k_i \lVert \mathbf c_i - \mathbf p\rVert}}
                   {\sum_j e^{-k_j \lVert \mathbf c_j - \mathbf p\rVert}},\qquad
        k_0 = 1\,\mathrm{m}^{-1}\ \text{(nearest)},\quad k_{1,2,3} = 4\,\mathrm{m}^{-1},

    ``points`` (..., 3) in metres, ``centroid`` (F, 3) of the triangles of the mesh the points
    are in (the deformed one). At head scale (centroids millimetres to centimetres away) the
    exponents are small: the weights are nearly equal, with a few per cent more for the
    nearest triangle.

    >>> c = torch.tensor([[0.0, 0, 0], [1, 0, 0]], dtype=torch.float64)
    >>> w = blend_weights(torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[0, 1, -1, -1]]), c)
    >>> [round(x, 4) for x in w[0].tolist()]   # e^0 : e^-4, normalised
    [0.982, 0.018, 0.0, 0.0]
    """
    if len(k) != 2 or not all(x >= 0 for x in k):
        raise ValueError(f"blend_weights: 'k' must be two rates >= 0 (nearest, neighbours; per "
                         f"metre), got {k!r}")
    rates = torch.tensor([k[0], k[1], k[1], k[1]], dtype=points.dtype, device=points.device)
    dist = (centroid[ids.clamp(min=0)] - points[..., None, :]).norm(dim=-1)
    logits = (-rates * dist).masked_fill(ids < 0, float("-inf"))
    return torch.softmax(logits, dim=-1)


def blend_matrices(points: Tensor, ids: Tensor, deformed: SimilarityFrames,
                   canonical: SimilarityFrames, *,
                   k: tuple[float, float] = INSTA_BLEND_K) -> tuple[Tensor, Tensor]:
    r"""``(M̄ (..., 4, 4), M̄′ (..., 4, 4))``: the blends :math:`\bar M = \sum_i w_i M_i` of the
    deformed and the canonical similarity frames of each sample's triangles ``ids`` (..., 4),
    both with the weights :func:`blend_weights` gives the deformed point ``points`` (..., 3)
    and the deformed centroids — as INSTA's released code does for the canonical blend too
    (the canonical point is what is being computed, so it cannot weight its own blend). With
    the same weights on both sides a similarity :math:`S` between the meshes
    (:math:`M_i = S M'_i`) factors out of the blend: :math:`\bar M = S\bar M'`.

    A linear blend of rotations is not a rotation: :math:`\bar M`'s 3×3 block shrinks where
    the blended frames differ — in their normals, and in their tangents, which follow each
    triangle's first edge, i.e. its vertex order. Two coplanar neighbours whose first edges
    are their shared edge, run in opposite directions, have opposite tangents and bitangents;
    their blend's tangential block is :math:`(w_A - w_B)\,[\hat{\mathbf t}\;\hat{\mathbf b}]`,
    nearly singular because the weights are nearly equal, and the map through its inverse
    amplifies every difference between the deformed and the canonical blend."""
    w = blend_weights(points, ids, deformed.centroid, k=k)
    j = ids.clamp(min=0)
    # both meshes' top 3×4 blocks [sR | a] side by side, (F, 24): one gather, one product
    table = torch.cat([torch.cat([f.rotation * f.scale[:, None, None], f.origin[..., None]],
                                 -1).reshape(-1, 12) for f in (deformed, canonical)], -1)
    top = (w[..., None, :] @ table[j]).reshape(*points.shape[:-1], 2, 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 3] = 1.0
    m = torch.cat([top, bottom], dim=-2)
    return m[..., 0, :, :], m[..., 1, :, :]


def map_points_insta(points: Tensor, ids: Tensor, deformed: SimilarityFrames,
                     canonical: SimilarityFrames, *,
                     k: tuple[float, float] = INSTA_BLEND_K,
                     matrices: tuple[Tensor, Tensor] | None = None) -> Tensor:
    r""":math:`(\mathbf p', 1)^\top = \bar M'\bar M^{-1}(\mathbf p, 1)^\top`: points (..., 3)
    near the deformed mesh into the canonical space through the blend of the frames of their
    triangles ``ids`` (..., 4) (:func:`blend_triangles`, :func:`blend_matrices`), computed as
    :math:`\mathbf p' = \bar a' + \bar A'\bar A^{-1}(\mathbf p - \bar a)` with
    :math:`\bar M = [[\bar A, \bar a], [0, 1]]`. ``matrices``: the two blends, when
    :func:`blend_matrices` has already computed them for these points
    (:func:`~nerf_edu.avatar.band.march_rays` maps points and directions with one blend).

    >>> v = torch.tensor([[0., 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    >>> t, adj = torch.tensor([[0, 1, 2]]), triangle_adjacency([[0, 1, 2]])
    >>> c = insta_frames(v, t)
    >>> d = insta_frames(2 * v + 1, t, canonical_area=c.area)   # a similarity: exact
    >>> p = torch.tensor([[1.5, 1.5, 1.5]], dtype=torch.float64)
    >>> map_points_insta(p, blend_triangles(torch.tensor([0]), adj), d, c).tolist()
    [[0.25, 0.25, 0.25]]
    """
    if matrices is None:
        matrices = blend_matrices(points, ids, deformed, canonical, k=k)
    m_d, m_c = matrices
    local = torch.linalg.solve(m_d[..., :3, :3], (points - m_d[..., :3, 3])[..., None])
    return m_c[..., :3, 3] + (m_c[..., :3, :3] @ local)[..., 0]


def map_directions_insta(directions: Tensor, points: Tensor, ids: Tensor,
                         deformed: SimilarityFrames, canonical: SimilarityFrames, *,
                         k: tuple[float, float] = INSTA_BLEND_K,
                         matrices: tuple[Tensor, Tensor] | None = None) -> Tensor:
    r""":math:`\mathbf d' = \operatorname{normalize}\bigl(\bar A'\bar A^{-1}\mathbf d\bigr)`,
    the 3×3 blocks of :math:`\bar M'` and :math:`\bar M^{-1}` as INSTA's released code maps
    directions: ``directions`` (..., 3) at ``points`` (..., 3) (the blend's weights depend on
    them) through triangles ``ids`` (..., 4); unit directions out. For a mesh moved by a
    rigid motion or a similarity this is the inverse rotation; otherwise
    :math:`\bar A'\bar A^{-1}` is not a rotation and the normalisation keeps directions unit.
    ``matrices`` as for :func:`map_points_insta`.
    """
    if matrices is None:
        matrices = blend_matrices(points, ids, deformed, canonical, k=k)
    m_d, m_c = matrices
    local = torch.linalg.solve(m_d[..., :3, :3], directions[..., None])
    out = (m_c[..., :3, :3] @ local)[..., 0]
    return out / out.norm(dim=-1, keepdim=True)


def drop_far_samples(distance: Tensor | np.ndarray,
                     threshold: float = INSTA_DISTANCE_THRESHOLD_M) -> tuple[Tensor, float]:
    """Keep-mask of samples within ``threshold`` (same unit as ``distance``; metres for the
    built-in heads, default INSTA's 0.025 m) and the fraction dropped.

    >>> keep, dropped = drop_far_samples(torch.tensor([0.0, 0.01, 0.03, 0.2]))
    >>> keep.tolist(), dropped
    ([True, True, False, False], 0.5)
    """
    if not threshold > 0:
        raise ValueError(f"drop_far_samples: 'threshold' must be positive (metres), got "
                         f"{threshold!r}")
    d = torch.as_tensor(distance)
    keep = d <= threshold
    dropped = 1.0 - float(keep.float().mean()) if keep.numel() else 0.0
    return keep, dropped


class CanonicalSamples(NamedTuple):
    """Samples mapped into the canonical space: ``points`` (N, 3) and unit ``directions``
    (N, 3) of the *kept* samples, ``keep`` (N_all,) bool mask over the input samples,
    ``triangle`` (N_all,) and ``distance`` (N_all,) from the nearest-triangle query, and
    ``dropped`` the fraction of samples left out."""

    points: Tensor
    directions: Tensor
    keep: Tensor
    triangle: Tensor
    distance: Tensor
    dropped: float


def to_canonical(
    points: Tensor,
    directions: Tensor,
    nearest,
    deformed: TriangleFrames,
    canonical: TriangleFrames,
    *,
    threshold: float | None = INSTA_DISTANCE_THRESHOLD_M,
) -> CanonicalSamples:
    """The whole deformation step for one frame: nearest triangle of each sample (``nearest``,
    a :class:`nerf_edu.avatar.nearest.NearestTriangle` of the frame's mesh), drop samples
    farther than ``threshold`` (None keeps all), map points and directions.

    ``points``, ``directions`` (N, 3) tensors; the nearest query runs in numpy (no gradient
    flows through the choice of triangle; the map itself is differentiable in ``points``).
    """
    flat_p = points.reshape(-1, 3)
    flat_d = directions.reshape(-1, 3)
    res = nearest.query(flat_p.detach().cpu().double().numpy(), max_distance=threshold)
    tri = torch.from_numpy(res.triangle).to(points.device)
    dist = torch.from_numpy(res.distance).to(points.device, points.dtype)
    if threshold is None:
        keep = torch.ones_like(tri, dtype=torch.bool)
        dropped = 0.0
    else:
        keep, dropped = drop_far_samples(dist, threshold)
    t = tri[keep]
    frames_d = TriangleFrames(*(x.to(points.dtype) for x in deformed))
    frames_c = TriangleFrames(*(x.to(points.dtype) for x in canonical))
    p = map_points(flat_p[keep], t, frames_d, frames_c)
    d = map_directions(flat_d[keep], t, frames_d, frames_c)
    return CanonicalSamples(p, d, keep, tri, dist, dropped)
