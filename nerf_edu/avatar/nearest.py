"""Nearest triangle of a mesh for a batch of points: exact, and fast on ~10⁴ triangles.

**Exact distance to one triangle.** The closest point of triangle :math:`(a, b, c)` to
:math:`p` lies in one of seven Voronoi regions of the triangle — three vertices, three edges,
the face (Ericson, *Real-Time Collision Detection*, §5.1.5). With
:math:`d_1 = (b-a)\\cdot(p-a)`, :math:`d_2 = (c-a)\\cdot(p-a)`, :math:`d_3 = (b-a)\\cdot(p-b)`,
:math:`d_4 = (c-a)\\cdot(p-b)`, :math:`d_5 = (b-a)\\cdot(p-c)`, :math:`d_6 = (c-a)\\cdot(p-c)`
and the signed areas :math:`v_a = d_3 d_6 - d_5 d_4`, :math:`v_b = d_5 d_2 - d_1 d_6`,
:math:`v_c = d_1 d_4 - d_3 d_2`, the region tests are sign tests on these numbers and the
closest point is :math:`a + v(b-a) + w(c-a)` with the region's :math:`(v, w)` —
:func:`closest_point_on_triangle` evaluates all regions at once, vectorised.

**Candidates with a proof.** Every point of triangle :math:`t` lies within its bounding radius
:math:`R_t = \\max_i \\lVert x_i - g_t\\rVert` of its centroid :math:`g_t`, so
:math:`\\operatorname{dist}(p, t) \\ge \\lVert p - g_t\\rVert - R`, :math:`R = \\max_t R_t`.
Query the :math:`k` nearest centroids (scipy's cKDTree), compute exact distances to them, and
let :math:`d^*` be the best. Any triangle outside the :math:`k` has
:math:`\\lVert p - g_t\\rVert \\ge \\rho_k` (the k-th centroid distance), hence distance
:math:`\\ge \\rho_k - R`; if :math:`\\rho_k - R \\ge d^*` no triangle outside can be closer and
the answer is exact. Points for which the bound does not close are re-queried with :math:`2k`,
up to all triangles — so the result always equals brute force.

The tree is built once per mesh (per frame) — keep the :class:`NearestTriangle` object, or use
:class:`MeshSequenceIndex`, which builds one per frame on first use and caches it.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "MeshSequenceIndex",
    "NearestResult",
    "NearestTriangle",
    "check_mesh_arrays",
    "closest_point_on_triangle",
    "nearest_triangle_brute",
]


class NearestResult(NamedTuple):
    """``triangle`` (N,) int64 index of the nearest triangle; ``distance`` (N,) Euclidean
    distance to it; ``closest`` (N, 3) the closest point on it; ``barycentric`` (N, 3) its
    barycentric coordinates :math:`(u, v, w)` with ``closest = u a + v b + w c``."""

    triangle: np.ndarray
    distance: np.ndarray
    closest: np.ndarray
    barycentric: np.ndarray


def closest_point_on_triangle(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on triangle (a, b, c) to p and its barycentric coordinates (Ericson's
    Voronoi-region method). All arguments (..., 3), broadcast together; returns
    ``(closest (..., 3), barycentric (..., 3))``.

    >>> a, b, c = np.array([0., 0, 0]), np.array([1., 0, 0]), np.array([0., 1, 0])
    >>> q, bary = closest_point_on_triangle(np.array([0.25, 0.25, 2.0]), a, b, c)
    >>> q.tolist(), bary.tolist()            # face region: straight down
    ([0.25, 0.25, 0.0], [0.5, 0.25, 0.25])
    >>> closest_point_on_triangle(np.array([2.0, 2.0, 0.0]), a, b, c)[0].tolist()   # edge bc
    [0.5, 0.5, 0.0]
    """
    p, a, b, c = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64) for x in (p, a, b, c)))
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1 = (ab * ap).sum(-1)
    d2 = (ac * ap).sum(-1)
    d3 = (ab * bp).sum(-1)
    d4 = (ac * bp).sum(-1)
    d5 = (ab * cp).sum(-1)
    d6 = (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        # Face region (default): v, w from the signed areas.
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        # Edge regions, checked from the last to the first so the first match wins.
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        on_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        v = np.where(on_bc, 1 - t_bc, v)
        w = np.where(on_bc, t_bc, w)
        t_ac = d2 / (d2 - d6)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        v = np.where(on_ac, 0.0, v)
        w = np.where(on_ac, t_ac, w)
        t_ab = d1 / (d1 - d3)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        v = np.where(on_ab, t_ab, v)
        w = np.where(on_ab, 0.0, w)
    # Vertex regions.
    at_c = (d6 >= 0) & (d5 <= d6)
    v = np.where(at_c, 0.0, v)
    w = np.where(at_c, 1.0, w)
    at_b = (d3 >= 0) & (d4 <= d3)
    v = np.where(at_b, 1.0, v)
    w = np.where(at_b, 0.0, w)
    at_a = (d1 <= 0) & (d2 <= 0)
    v = np.where(at_a, 0.0, v)
    w = np.where(at_a, 0.0, w)
    closest = a + v[..., None] * ab + w[..., None] * ac
    bary = np.stack([1 - v - w, v, w], axis=-1)
    return closest, bary


def nearest_triangle_brute(
    points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray, *, chunk: int = 256
) -> NearestResult:
    """The reference: exact distance from every point (N, 3) to every triangle (F, 3) of the
    mesh (``vertices`` (V, 3)), keeping the smallest (first index on ties). O(N·F).

    >>> v = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> t = np.array([[0, 1, 2], [0, 1, 3]])
    >>> nearest_triangle_brute(np.array([[0.2, 0.1, 3.0]]), v, t).triangle.tolist()
    [1]
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(triangles)]
    a, b, c = tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]
    out_t = np.empty(len(points), dtype=np.int64)
    out_d = np.empty(len(points))
    out_q = np.empty((len(points), 3))
    out_b = np.empty((len(points), 3))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, :]
        q, bary = closest_point_on_triangle(p, a, b, c)
        d2 = ((q - p) ** 2).sum(-1)
        best = np.argmin(d2, axis=1)
        rows = np.arange(len(best))
        out_t[s : s + chunk] = best
        out_d[s : s + chunk] = np.sqrt(d2[rows, best])
        out_q[s : s + chunk] = q[rows, best]
        out_b[s : s + chunk] = bary[rows, best]
    return NearestResult(out_t, out_d, out_q, out_b)


def check_mesh_arrays(name: str, vertices, triangles) -> tuple[np.ndarray, np.ndarray]:
    """``vertices`` (V, 3) as C-contiguous float64 and ``triangles`` (F, 3) as int64, checked:
    F > 0, indices in range, finite coordinates; a ValueError names ``name`` and the fix."""
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    t = np.ascontiguousarray(triangles, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name}: 'vertices' must be (V, 3), got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 3 or len(t) == 0:
        raise ValueError(f"{name}: 'triangles' must be (F, 3) with F > 0, got {t.shape}")
    if t.min() < 0 or t.max() >= len(v):
        raise ValueError(f"{name}: 'triangles' index vertices out of range [0, {len(v)})")
    if not np.isfinite(v).all():
        raise ValueError(f"{name}: 'vertices' contain NaN or inf; give finite coordinates")
    return v, t


class NearestTriangle:
    """Exact nearest-triangle queries on one mesh through cKDTrees over triangle centroids
    (see the module docstring for the bound that makes it exact).

    Triangles are grouped by their bounding radius :math:`R_t` (a new group each time
    :math:`R_t` doubles), one tree per group with its own bound :math:`R_G = \\max_{t\\in G}
    R_t`, so that a few large triangles (a neck cap, the back of a scanned head) do not
    loosen the test for all the small ones. ``vertices`` (V, 3), ``triangles`` (F, 3);
    ``k`` the initial number of candidates per group.

    >>> import trimesh
    >>> s = trimesh.creation.icosphere(subdivisions=3)
    >>> index = NearestTriangle(s.vertices, s.faces)
    >>> p = np.array([[0.0, 0.0, 2.0], [0.3, -0.2, 0.1]])
    >>> r = index.query(p)
    >>> ref = nearest_triangle_brute(p, s.vertices, s.faces)
    >>> bool(np.allclose(r.distance, ref.distance)), r.triangle.tolist() == ref.triangle.tolist()
    (True, True)
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, *, k: int = 16) -> None:
        from scipy.spatial import cKDTree

        self.vertices, self.triangles = check_mesh_arrays("NearestTriangle", vertices,
                                                          triangles)
        self.corners = self.vertices[self.triangles]  # (F, 3, 3)
        self.centroids = self.corners.mean(1)
        radius = np.linalg.norm(self.corners - self.centroids[:, None], axis=-1).max(1)
        #: R = max_t R_t over the whole mesh.
        self.bound = float(radius.max())
        # Groups of triangles whose R_t lie within a factor 2 of each other.
        level = np.floor(np.log2(np.maximum(radius, 1e-300) / max(radius.max(), 1e-300)))
        level = np.maximum(level, -30)
        self.groups: list[tuple[np.ndarray, float, object]] = []
        for value in np.unique(level):
            ids = np.flatnonzero(level == value)
            self.groups.append((ids, float(radius[ids].max()), cKDTree(self.centroids[ids])))
        self.k = int(k)
        #: Work counters of the last query: exact point–triangle tests and k-NN rounds.
        self.last_tests = 0
        self.last_rounds = 0

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    def _exact(self, points: np.ndarray, candidates: np.ndarray):
        corners = self.corners[candidates]  # (n, k, 3, 3)
        p = points[:, None, :]
        q, bary = closest_point_on_triangle(p, corners[..., 0, :], corners[..., 1, :],
                                            corners[..., 2, :])
        d2 = ((q - p) ** 2).sum(-1)
        best = _argmin_ties_lowest(d2, candidates)
        rows = np.arange(len(points))
        return candidates[rows, best], d2[rows, best], q[rows, best], bary[rows, best]

    def query(self, points: np.ndarray, max_distance: float | None = None) -> NearestResult:
        """Nearest triangle of each point (..., 3); equals :func:`nearest_triangle_brute`.

        With ``max_distance``, the search stops for a point as soon as no triangle can be
        within ``max_distance`` of it: such points (and only such) get a ``distance`` that is
        merely guaranteed ``> max_distance`` — all a distance threshold needs, at a fraction
        of the work for points far from the mesh."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape[-1:] != (3,):
            raise ValueError(f"NearestTriangle.query: 'points' must be (..., 3), got {pts.shape}")
        shape = pts.shape[:-1]
        pts = pts.reshape(-1, 3)
        n = len(pts)
        tri = np.full(n, -1, dtype=np.int64)
        dist2 = np.full(n, np.inf)
        closest = np.zeros((n, 3))
        bary = np.zeros((n, 3))
        self.last_tests, self.last_rounds = 0, 0

        def update(todo, t, d2, q, b):
            better = (d2 < dist2[todo]) | ((d2 == dist2[todo]) & (t < tri[todo]))
            sel = todo[better]
            tri[sel], dist2[sel], closest[sel], bary[sel] = (t[better], d2[better], q[better],
                                                             b[better])

        start = np.arange(n)
        if max_distance is not None:
            # One nearest centroid per group bounds every triangle: points that no triangle
            # can be within max_distance of need no exact test at all.
            lower = np.full(n, np.inf)
            for _, bound, tree in self.groups:
                rho, _ = tree.query(pts, k=1)
                lower = np.minimum(lower, rho - bound)
            far = lower > max_distance
            dist2[far] = lower[far] ** 2
            start = start[~far]
        # Per group: the points still unresolved and the k to query them with next.
        state = [(start, min(self.k, len(ids))) for ids, _, _ in self.groups]
        while any(len(todo) for todo, _ in state):
            self.last_rounds += 1
            pending = []
            for g, (group, (todo, k)) in enumerate(zip(self.groups, state, strict=True)):
                ids, bound, tree = group
                if not len(todo):
                    pending.append((g, todo, None, k))
                    continue
                rho, local = tree.query(pts[todo], k=k)
                local = np.asarray(local).reshape(len(todo), k)
                rho = np.asarray(rho).reshape(len(todo), k)
                update(todo, *self._exact(pts[todo], ids[local]))
                self.last_tests += local.size
                pending.append((g, todo, rho[:, -1] - bound if k < len(ids) else None, k))
            # Resolve against the best distance over all groups found so far.
            for g, todo, lower, k in pending:
                if lower is None:
                    state[g] = (todo[:0], k)
                    continue
                resolved = (lower > 0) & (lower**2 >= dist2[todo])
                if max_distance is not None:
                    resolved |= lower > max_distance
                unresolved = ~resolved
                state[g] = (todo[unresolved], min(2 * k, len(self.groups[g][0])))
        return NearestResult(tri.reshape(shape), np.sqrt(dist2).reshape(shape),
                             closest.reshape(*shape, 3), bary.reshape(*shape, 3))


def _argmin_ties_lowest(d2: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Column of the minimum of each row of d2; among exact ties the one with the lowest id."""
    m = d2.min(axis=1, keepdims=True)
    masked = np.where(d2 == m, ids, np.iinfo(np.int64).max)
    return np.argmin(masked, axis=1)


class MeshSequenceIndex:
    """Nearest-triangle structures for every frame of a tracked-mesh sequence (same triangles,
    per-frame ``vertices`` (N, V, 3)), each built on first use and cached.

    >>> import trimesh
    >>> s = trimesh.creation.icosphere(subdivisions=2)
    >>> seq = MeshSequenceIndex(np.stack([s.vertices, 2 * s.vertices]), s.faces)
    >>> seq.frame(1) is seq.frame(1), round(float(seq.frame(1).query([[0, 0, 3.0]]).distance[0]), 2)
    (True, 1.0)
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, *, k: int = 16) -> None:
        self.vertices = np.asarray(vertices)
        if self.vertices.ndim != 3 or self.vertices.shape[-1] != 3:
            raise ValueError(f"MeshSequenceIndex: 'vertices' must be (N, V, 3), got "
                             f"{self.vertices.shape}")
        self.triangles = np.asarray(triangles, dtype=np.int64)
        self.k = k
        self._cache: dict[int, NearestTriangle] = {}

    def __len__(self) -> int:
        return len(self.vertices)

    def frame(self, i: int) -> NearestTriangle:
        i = int(i)
        if i not in self._cache:
            self._cache[i] = NearestTriangle(self.vertices[i], self.triangles, k=self.k)
        return self._cache[i]
