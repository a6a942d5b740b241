r"""Nearest triangle through a bounding-volume hierarchy: what the avatar trainer queries.

:class:`~nerf_edu.avatar.nearest.NearestTriangle` is the readable reference: a kd-tree over
triangle centroids, with a bound that proves the answer exact. A **bounding-volume hierarchy**
(BVH) answers the same question by pruning *boxes* instead of centroids. Its nodes are
axis-aligned boxes; each inner node's box holds its two children's, each leaf's box holds one
triangle. For a query point :math:`\mathbf p` the distance to anything inside a box
:math:`B = [\mathbf l, \mathbf u]` is at least

.. math::
    \operatorname{dist}(\mathbf p, B) = \bigl\lVert \max(\mathbf l - \mathbf p,\ 0,\
    \mathbf p - \mathbf u) \bigr\rVert ,

so a depth-first descent that visits the nearer child first and skips every box with
:math:`\operatorname{dist}(\mathbf p, B)^2 \ge d^{*2}` (the best squared distance found so far)
never misses the nearest triangle: the answer is exact, like brute force, while each query
touches :math:`O(\log F)` boxes on a well-shaped mesh. Unlike the centroid bound
:math:`\lVert\mathbf p - g_t\rVert - R_t`, a box bound does not loosen when a few triangles are
large (a neck cap, a scanned back of the head).

:class:`MeshBVH` wraps libigl's AABB tree (``igl.AABB``, C++, float64), built once per mesh —
one per tracked frame, about 20 ms and 5 MB for a 28 k-triangle head. On CUDA,
:class:`WarpMeshBVH` runs the same query on the device through NVIDIA Warp's mesh BVH (float32)
when ``warp-lang`` is installed. :func:`make_bvh` picks one; without libigl (a platform with no
wheel) it falls back, with one warning, to the exact kd-tree reference.

>>> import trimesh
>>> s = trimesh.creation.icosphere(subdivisions=3)
>>> bvh = make_bvh(s.vertices, s.faces)
>>> r = bvh.query(np.array([[0.0, 0.0, 2.0], [0.3, -0.2, 0.1]]))
>>> ref = nearest_triangle_brute(np.array([[0.0, 0.0, 2.0], [0.3, -0.2, 0.1]]), s.vertices,
...                              s.faces)
>>> bool(np.allclose(r.distance, ref.distance, rtol=0, atol=1e-15))
True
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
from torch import Tensor

from nerf_edu.avatar.nearest import (
    NearestResult,
    NearestTriangle,
    check_mesh_arrays,
    closest_point_on_triangle,
    nearest_triangle_brute,
)

__all__ = [
    "BVH_BACKENDS",
    "MeshBVH",
    "WarpMeshBVH",
    "bvh_backend",
    "make_bvh",
    "nearest_triangle_brute",
]

#: What :func:`make_bvh` can build: libigl's tree (CPU, float64), Warp's (CUDA or CPU,
#: float32), the kd-tree reference (CPU, float64, exact, slower).
BVH_BACKENDS = ("igl", "warp", "kdtree")

_warned: set[str] = set()


def _igl():
    try:
        import igl
    except ImportError:
        return None
    return igl if hasattr(igl, "AABB") else None


def _warp():
    try:
        import warp as wp
    except ImportError:
        return None
    return wp


def bvh_backend(device: torch.device | str = "cpu", backend: str = "auto") -> str:
    """The backend :func:`make_bvh` uses for tensors on ``device``: ``"auto"`` gives Warp on
    CUDA when it can be imported, else libigl, else the kd-tree reference (with one warning)."""
    if backend not in ("auto", *BVH_BACKENDS):
        raise ValueError(f"bvh_backend: 'backend' must be 'auto' or one of {BVH_BACKENDS}, got "
                         f"{backend!r}")
    device = torch.device(device)
    if backend == "auto":
        if device.type == "cuda" and _warp() is not None:
            return "warp"
        if _igl() is not None:
            return "igl"
        if "igl" not in _warned:
            _warned.add("igl")
            warnings.warn("libigl is not installed (pip install libigl): nearest-triangle "
                          "queries use the exact kd-tree reference, about 25x slower",
                          stacklevel=2)
        return "kdtree"
    if backend == "igl" and _igl() is None:
        raise ValueError("bvh_backend: backend 'igl' needs libigl (pip install libigl)")
    if backend == "warp" and _warp() is None:
        raise ValueError("bvh_backend: backend 'warp' needs NVIDIA Warp (pip install warp-lang)")
    return backend


class MeshBVH:
    """Exact nearest triangle of one mesh through libigl's AABB tree.

    ``vertices`` (V, 3), ``triangles`` (F, 3), checked as
    :class:`~nerf_edu.avatar.nearest.NearestTriangle` checks them. :meth:`nearest` is the hot
    path (triangle and distance, torch in and out); :meth:`query` returns the full
    :class:`~nerf_edu.avatar.nearest.NearestResult` of the reference.
    """

    backend = "igl"

    def __init__(self, vertices, triangles) -> None:
        igl = _igl()
        if igl is None:
            raise ImportError("MeshBVH needs libigl (pip install libigl)")
        self.vertices, self.triangles = check_mesh_arrays("MeshBVH", vertices, triangles)
        self._tree = igl.AABB()
        self._tree.init(self.vertices, self.triangles)

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @property
    def nbytes(self) -> int:
        """Memory held, for cache budgets (:meth:`bytes_for`)."""
        return self.bytes_for(len(self.vertices), len(self.triangles))

    @staticmethod
    def bytes_for(n_vertices: int, n_triangles: int) -> int:
        """Memory of the tree of a mesh of this size: about two boxes and two pointers per
        triangle (176 bytes, measured: 5.1 MB for 28.5 k triangles), plus the float64
        vertices and int64 triangles it queries."""
        return int(24 * n_vertices + 24 * n_triangles + 176 * n_triangles)

    def squared_distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(d² (N,), triangle (N,), closest point (N, 3))`` for points (N, 3) float64."""
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if len(pts) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        return self._tree.squared_distance(self.vertices, self.triangles, pts)

    def nearest(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """``(triangle (N,) int64, distance (N,))`` of points (N, 3), on their device (the
        query itself runs on the CPU in float64)."""
        d2, tri, _ = self.squared_distance(points.detach().to("cpu", torch.float64).numpy())
        return (torch.from_numpy(tri).to(points.device),
                torch.from_numpy(np.sqrt(d2)).to(points.device, points.dtype))

    def first_hit(self, origins: Tensor, directions: Tensor) -> Tensor:
        """(R,) distance along each ray (R, 3) to the first triangle it hits (``inf`` for rays
        that miss), on the rays' device: the same tree, cast instead of queried."""
        return self.first_hit_triangle(origins, directions)[0]

    def first_hit_triangle(self, origins: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        """``(t (R,), triangle (R,) int64)``: :meth:`first_hit`'s distance along each ray (in
        units of the direction's length; ``inf`` for rays that miss) and the triangle hit there
        (−1 for a miss), on the rays' device — libigl's ``intersect_ray_first``."""
        o = np.ascontiguousarray(origins.detach().to("cpu", torch.float64).numpy().reshape(-1, 3))
        d = np.ascontiguousarray(directions.detach().to("cpu", torch.float64).numpy()
                                 .reshape(-1, 3))
        if len(o) == 0:
            return (torch.zeros(0, dtype=origins.dtype, device=origins.device),
                    torch.zeros(0, dtype=torch.int64, device=origins.device))
        tri, t, _ = self._tree.intersect_ray_first(self.vertices, self.triangles, o, d)
        tri = np.asarray(tri, dtype=np.int64)
        t = np.where(tri >= 0, t, np.inf)
        return (torch.from_numpy(t).to(origins.device, origins.dtype),
                torch.from_numpy(np.where(tri >= 0, tri, -1)).to(origins.device))

    def query(self, points: np.ndarray, max_distance: float | None = None) -> NearestResult:
        """Nearest triangle of each point (..., 3), as
        :meth:`~nerf_edu.avatar.nearest.NearestTriangle.query` (``max_distance`` is accepted
        for the same interface; the tree answers every point exactly)."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape[-1:] != (3,):
            raise ValueError(f"MeshBVH.query: 'points' must be (..., 3), got {pts.shape}")
        shape = pts.shape[:-1]
        d2, tri, closest = self.squared_distance(pts.reshape(-1, 3))
        bary = _barycentric(self.vertices[self.triangles[tri]], pts.reshape(-1, 3))
        return NearestResult(tri.reshape(shape), np.sqrt(d2).reshape(shape),
                             closest.reshape(*shape, 3), bary.reshape(*shape, 3))


def _barycentric(corners: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (N, 3) of the closest point of each point on its triangle
    (corners (N, 3, 3)), by the reference's Voronoi-region formula."""
    _, bary = closest_point_on_triangle(points, corners[:, 0], corners[:, 1], corners[:, 2])
    return bary


class WarpMeshBVH:
    """Nearest triangle of one mesh through NVIDIA Warp's mesh BVH, on the device of the
    queries (CUDA, or Warp's CPU backend). float32: distances agree with the float64 reference
    to about 1e-7 of the mesh size. Same :meth:`nearest` interface as :class:`MeshBVH`."""

    backend = "warp"
    _kernel = None

    def __init__(self, vertices, triangles, device: torch.device | str = "cuda") -> None:
        wp = _warp()
        if wp is None:
            raise ImportError("WarpMeshBVH needs NVIDIA Warp (pip install warp-lang)")
        vertices, triangles = check_mesh_arrays("WarpMeshBVH", vertices, triangles)
        self.device = torch.device(device)
        self.vertices, self.triangles = vertices, triangles
        wdev = "cpu" if self.device.type == "cpu" else f"cuda:{self.device.index or 0}"
        self._wp, self._wdev = wp, wdev
        self._points = wp.array(vertices.astype(np.float32), dtype=wp.vec3, device=wdev)
        self._indices = wp.array(triangles.astype(np.int32).reshape(-1), dtype=wp.int32,
                                 device=wdev)
        self._mesh = wp.Mesh(points=self._points, indices=self._indices)
        self._bound = float(np.linalg.norm(vertices.max(0) - vertices.min(0))) * 4 + 1.0

    @property
    def n_triangles(self) -> int:
        return len(self.triangles)

    @property
    def nbytes(self) -> int:
        return int((self.vertices.nbytes + self.triangles.nbytes) // 2 + 64 * len(self.triangles))

    @classmethod
    def _get_kernel(cls):
        if cls._kernel is None:
            wp = _warp()

            @wp.kernel
            def nearest_kernel(mesh: wp.uint64, points: wp.array(dtype=wp.vec3),
                               max_dist: float, face: wp.array(dtype=wp.int64),
                               dist: wp.array(dtype=float)):
                i = wp.tid()
                q = wp.mesh_query_point_no_sign(mesh, points[i], max_dist)
                if q.result:
                    closest = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
                    face[i] = wp.int64(q.face)
                    dist[i] = wp.length(closest - points[i])
                else:
                    face[i] = wp.int64(-1)
                    dist[i] = max_dist

            cls._kernel = nearest_kernel
        return cls._kernel

    def nearest(self, points: Tensor) -> tuple[Tensor, Tensor]:
        wp = self._wp
        p = points.detach().to(self.device, torch.float32).contiguous().reshape(-1, 3)
        face = torch.empty(len(p), dtype=torch.int64, device=self.device)
        dist = torch.empty(len(p), dtype=torch.float32, device=self.device)
        if len(p):
            wp.launch(self._get_kernel(), dim=len(p),
                      inputs=[self._mesh.id, wp.from_torch(p, dtype=wp.vec3), self._bound,
                              wp.from_torch(face), wp.from_torch(dist)], device=self._wdev)
        return face.to(points.device), dist.to(points.device, points.dtype)

    _ray_kernel = None

    @classmethod
    def _get_ray_kernel(cls):
        if cls._ray_kernel is None:
            wp = _warp()

            @wp.kernel
            def first_hit_kernel(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3),
                                 directions: wp.array(dtype=wp.vec3), max_t: float,
                                 t: wp.array(dtype=float), face: wp.array(dtype=wp.int64)):
                i = wp.tid()
                q = wp.mesh_query_ray(mesh, origins[i], directions[i], max_t)
                if q.result:
                    t[i] = q.t
                    face[i] = wp.int64(q.face)
                else:
                    t[i] = wp.inf
                    face[i] = wp.int64(-1)

            cls._ray_kernel = first_hit_kernel
        return cls._ray_kernel

    def first_hit(self, origins: Tensor, directions: Tensor) -> Tensor:
        return self.first_hit_triangle(origins, directions)[0]

    def first_hit_triangle(self, origins: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        """As :meth:`MeshBVH.first_hit_triangle`, through Warp's ``mesh_query_ray`` (float32)."""
        wp = self._wp
        o = origins.detach().to(self.device, torch.float32).contiguous().reshape(-1, 3)
        d = directions.detach().to(self.device, torch.float32).contiguous().reshape(-1, 3)
        t = torch.empty(len(o), dtype=torch.float32, device=self.device)
        face = torch.empty(len(o), dtype=torch.int64, device=self.device)
        if len(o):
            wp.launch(self._get_ray_kernel(), dim=len(o),
                      inputs=[self._mesh.id, wp.from_torch(o, dtype=wp.vec3),
                              wp.from_torch(d, dtype=wp.vec3), 1e6, wp.from_torch(t),
                              wp.from_torch(face)],
                      device=self._wdev)
        return t.to(origins.device, origins.dtype), face.to(origins.device)

    def query(self, points: np.ndarray, max_distance: float | None = None) -> NearestResult:
        pts = np.asarray(points, dtype=np.float64)
        shape = pts.shape[:-1]
        tri, _ = self.nearest(torch.from_numpy(pts.reshape(-1, 3)))
        tri = tri.cpu().numpy()
        flat = pts.reshape(-1, 3)
        corners = self.vertices[self.triangles[tri]]
        closest, bary = closest_point_on_triangle(flat, corners[:, 0], corners[:, 1],
                                                  corners[:, 2])
        dist = np.linalg.norm(closest - flat, axis=-1)
        return NearestResult(tri.reshape(shape), dist.reshape(shape),
                             closest.reshape(*shape, 3), bary.reshape(*shape, 3))


class _KdTreeBVH(NearestTriangle):
    """The kd-tree reference behind the :meth:`MeshBVH.nearest` interface (the fallback)."""

    backend = "kdtree"

    @property
    def nbytes(self) -> int:
        return int(self.corners.nbytes * 2 + self.vertices.nbytes)

    def nearest(self, points: Tensor) -> tuple[Tensor, Tensor]:
        r = self.query(points.detach().to("cpu", torch.float64).numpy())
        return (torch.from_numpy(r.triangle).to(points.device),
                torch.from_numpy(r.distance).to(points.device, points.dtype))

    def first_hit(self, origins: Tensor, directions: Tensor) -> Tensor:
        """No ray casting here: every ray is treated as missing the mesh (nothing is skipped
        as occluded, which is always safe)."""
        return self.first_hit_triangle(origins, directions)[0]

    def first_hit_triangle(self, origins: Tensor, directions: Tensor) -> tuple[Tensor, Tensor]:
        """Every ray a miss: ``(inf, -1)`` for each."""
        return (torch.full(origins.shape[:-1], float("inf"), dtype=origins.dtype,
                           device=origins.device),
                torch.full(origins.shape[:-1], -1, dtype=torch.int64, device=origins.device))


def make_bvh(vertices, triangles, *, device: torch.device | str = "cpu",
             backend: str = "auto"):
    """The nearest-triangle index of one mesh for queries on ``device`` (see
    :func:`bvh_backend`): a :class:`MeshBVH`, a :class:`WarpMeshBVH` or the kd-tree
    reference, all with ``nearest(points) -> (triangle, distance)`` and ``query``."""
    kind = bvh_backend(device, backend)
    if kind == "igl":
        return MeshBVH(vertices, triangles)
    if kind == "warp":
        return WarpMeshBVH(vertices, triangles, device=device)
    return _KdTreeBVH(vertices, triangles)
