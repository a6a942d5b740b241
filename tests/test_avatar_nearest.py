"""Nearest triangle: Ericson's closest point against an independent reference, and both
accelerated queries — the kd-tree reference and the BVH the trainer uses (libigl's AABB tree,
and NVIDIA Warp's where it is installed) — against brute force on the procedural head, the
bunny and the ICT head."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from nerf_edu.avatar.bvh import MeshBVH, WarpMeshBVH, make_bvh
from nerf_edu.avatar.head import make_head
from nerf_edu.avatar.nearest import (
    MeshSequenceIndex,
    NearestTriangle,
    closest_point_on_triangle,
    nearest_triangle_brute,
)


def _segment_closest(p, a, b):
    t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
    return a + t * (b - a)


def _reference_closest(p, a, b, c):
    """Independent reference: the projection onto the plane if it falls inside the triangle,
    else the best of the three edge segments."""
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    q = p - np.dot(p - a, n) * n
    inside = all(np.dot(np.cross(y - x, q - x), n) >= 0 for x, y in ((a, b), (b, c), (c, a)))
    if inside:
        return q
    cands = [_segment_closest(p, x, y) for x, y in ((a, b), (b, c), (c, a))]
    return min(cands, key=lambda x: np.linalg.norm(p - x))


coord = st.floats(-2, 2, allow_nan=False)
vec = st.tuples(coord, coord, coord).map(np.array)


@given(vec, vec, vec, vec)
def test_closest_point_matches_reference(p, a, b, c):
    area = np.linalg.norm(np.cross(b - a, c - a))
    if area < 1e-3:
        return  # nearly degenerate: the plane projection reference is ill-conditioned
    q, bary = closest_point_on_triangle(p, a, b, c)
    ref = _reference_closest(p, a, b, c)
    assert np.linalg.norm(p - q) == pytest.approx(np.linalg.norm(p - ref), abs=1e-9)
    assert np.all(bary >= -1e-12) and bary.sum() == pytest.approx(1.0)
    assert np.allclose(bary[0] * a + bary[1] * b + bary[2] * c, q, atol=1e-12)


def test_closest_point_regions():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    cases = {(-1.0, -1.0, 0.0): (0, 0, 0), (2.0, -1.0, 1.0): (1, 0, 0),
             (-1.0, 3.0, 0): (0, 1, 0), (0.5, -2.0, 0.0): (0.5, 0, 0),
             (-2.0, 0.5, 0): (0, 0.5, 0), (0.2, 0.3, -4): (0.2, 0.3, 0)}
    for p, expected in cases.items():
        q, _ = closest_point_on_triangle(np.array(p), a, b, c)
        assert np.allclose(q, expected, atol=1e-15), (p, q)


def _warp_index(v, f):
    pytest.importorskip("warp")
    return WarpMeshBVH(v, f, device="cpu")


#: The exact indices (float64) and their tolerance against brute force, in metres.
INDICES = {"kdtree": (NearestTriangle, 1e-12), "bvh": (MeshBVH, 1e-12)}


def _assert_equal_to_brute(index, points, vertices, triangles, atol=1e-12):
    got = index.query(points)
    ref = nearest_triangle_brute(points, vertices, triangles)
    np.testing.assert_allclose(got.distance, ref.distance, rtol=0, atol=atol)
    # Same triangle, except where another triangle is equally close (shared vertex or edge).
    differ = got.triangle != ref.triangle
    if differ.any():
        corners = vertices[triangles[got.triangle[differ]]]
        q, _ = closest_point_on_triangle(points[differ], corners[:, 0], corners[:, 1],
                                         corners[:, 2])
        np.testing.assert_allclose(np.linalg.norm(q - points[differ], axis=1),
                                   ref.distance[differ], atol=max(atol, 1e-12))
    # the closest point lies on the chosen triangle at the reported barycentric coordinates
    corners = vertices[triangles[got.triangle]]
    np.testing.assert_allclose((got.barycentric[..., None] * corners).sum(1), got.closest,
                               atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(got.closest - points, axis=1), got.distance,
                               atol=max(atol, 1e-12))
    return got, ref


def _near_surface_points(vertices, n, scale, rng):
    lo, hi = vertices.min(0), vertices.max(0)
    near = vertices[rng.integers(0, len(vertices), n)] + rng.normal(scale=scale, size=(n, 3))
    far = rng.uniform(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo), size=(n // 4, 3))
    return np.concatenate([near, far, vertices[:20]])  # on-vertex points are exact ties


@pytest.mark.parametrize("kind", INDICES)
def test_head_matches_brute_force(kind):
    head = make_head(0, subdivisions=4, eye_subdivisions=2)
    rng = np.random.default_rng(1)
    pts = _near_surface_points(head.vertices, 600, 0.01, rng)
    cls, atol = INDICES[kind]
    index = cls(head.vertices, head.triangles)
    got, ref = _assert_equal_to_brute(index, pts, head.vertices, head.triangles, atol)
    if kind == "kdtree":  # ties go to the lowest triangle id, as in brute force
        assert (got.triangle == ref.triangle).mean() > 0.95
        assert index.last_tests < 0.2 * len(pts) * len(head.triangles)  # it did prune


@pytest.mark.parametrize("kind", INDICES)
def test_bunny_matches_brute_force(shared_data, kind):
    import trimesh

    mesh = trimesh.load(shared_data / "bunny.obj", process=False)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    assert len(f) == 4968
    pts = _near_surface_points(v, 800, 0.005, np.random.default_rng(2))
    cls, atol = INDICES[kind]
    _assert_equal_to_brute(cls(v, f), pts, v, f, atol)


@pytest.mark.parametrize("kind", INDICES)
def test_ict_head_matches_brute_force(shared_data, kind):
    from nerf_edu.avatar.ict import load_ict_model

    model = load_ict_model(shared_data / "ict_face" / "ict_face_model.npz")
    v, f = model.vertices, model.triangles
    pts = _near_surface_points(v, 160, 0.01, np.random.default_rng(3))
    cls, atol = INDICES[kind]
    _assert_equal_to_brute(cls(v, f), pts, v, f, atol)


def test_warp_bvh_matches_brute_force_to_float32():
    head = make_head(0, subdivisions=3, eye_subdivisions=1)
    pts = _near_surface_points(head.vertices, 300, 0.01, np.random.default_rng(5))
    index = _warp_index(head.vertices, head.triangles)
    _assert_equal_to_brute(index, pts, head.vertices, head.triangles, atol=2e-6)




@given(st.integers(0, 2**31 - 1), st.integers(1, 40), st.integers(1, 30))
def test_bvh_equals_brute_force_on_random_meshes(seed, n_triangles, n_points):
    """Property: on random triangle soups (slivers, shared vertices, far and near points) the
    BVH's distance is the brute-force minimum."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-1, 1, size=(n_triangles + 2, 3))
    f = np.stack([rng.choice(len(v), 3, replace=False) for _ in range(n_triangles)])
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    f = f[area > 1e-9]
    if not len(f):
        return
    p = np.concatenate([rng.uniform(-2, 2, size=(n_points, 3)), v[:2]])
    got = MeshBVH(v, f).query(p)
    ref = nearest_triangle_brute(p, v, f)
    np.testing.assert_allclose(got.distance, ref.distance, rtol=0, atol=1e-12)


def _brute_first_hit(o, d, v, f):
    """Möller–Trumbore against every triangle: the smallest t > 0 (inf when none)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1, e2 = b - a, c - a
    out = np.full(len(o), np.inf)
    for i in range(len(o)):
        h = np.cross(d[i], e2)
        det = (e1 * h).sum(1)
        ok = np.abs(det) > 1e-15
        inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
        s = o[i] - a
        u = (s * h).sum(1) * inv
        q = np.cross(s, e1)
        w = (q * d[i]).sum(1) * inv
        t = (q * e2).sum(1) * inv
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 0)
        if hit.any():
            out[i] = t[hit].min()
    return out


def test_first_hit_matches_brute_force():
    import torch

    head = make_head(0, subdivisions=3, eye_subdivisions=1)
    rng = np.random.default_rng(6)
    o = np.tile([[0.0, 0.1, 1.0]], (200, 1)) + rng.normal(scale=0.01, size=(200, 3))
    target = head.vertices[rng.integers(0, len(head.vertices), 200)] + rng.normal(
        scale=0.05, size=(200, 3))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = MeshBVH(head.vertices, head.triangles).first_hit(torch.from_numpy(o),
                                                        torch.from_numpy(d)).numpy()
    ref = _brute_first_hit(o, d, head.vertices, head.triangles)
    assert np.isfinite(ref).any() and np.isinf(ref).any()
    np.testing.assert_array_equal(np.isfinite(t), np.isfinite(ref))
    # libigl's ray-triangle test rounds to about 1e-8 of the distance (metres here)
    np.testing.assert_allclose(t[np.isfinite(t)], ref[np.isfinite(ref)], rtol=1e-7, atol=0)


def test_make_bvh_backends():
    import torch

    head = make_head(0, subdivisions=2, eye_subdivisions=1)
    p = torch.from_numpy(head.vertices[:10] + 0.003)
    ref = nearest_triangle_brute(p.numpy(), head.vertices, head.triangles).distance
    for backend in ("igl", "kdtree"):
        index = make_bvh(head.vertices, head.triangles, backend=backend)
        assert index.backend == backend and index.nbytes > 0
        tri, dist = index.nearest(p)
        assert tri.dtype == torch.int64 and dist.dtype == torch.float64
        np.testing.assert_allclose(dist.numpy(), ref, atol=1e-12)
    assert make_bvh(head.vertices, head.triangles).backend == "igl"  # auto on the CPU
    with pytest.raises(ValueError, match="backend"):
        make_bvh(head.vertices, head.triangles, backend="octree")


def test_sequence_index_caches_per_frame():
    head = make_head(0, subdivisions=3, eye_subdivisions=1)
    seq = MeshSequenceIndex(np.stack([head.vertices, head.vertices + [0.1, 0, 0]]),
                            head.triangles)
    assert seq.frame(0) is seq.frame(0) and seq.frame(0) is not seq.frame(1)
    p = head.vertices[:5] + [0.1, 0, 0]
    assert np.allclose(seq.frame(1).query(p).distance, 0.0, atol=1e-12)


@pytest.mark.parametrize("cls", [NearestTriangle, MeshBVH])
def test_bad_input(cls):
    with pytest.raises(ValueError, match="out of range"):
        cls(np.zeros((3, 3)), np.array([[0, 1, 5]]))
    with pytest.raises(ValueError, match="NaN"):
        cls(np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]), np.array([[0, 1, 2]]))
    with pytest.raises(ValueError, match="points"):
        cls(np.eye(3), np.array([[0, 1, 2]])).query(np.zeros((4, 2)))


def test_max_distance_keeps_near_points_exact():
    head = make_head(0, subdivisions=3, eye_subdivisions=1)
    rng = np.random.default_rng(4)
    pts = _near_surface_points(head.vertices, 300, 0.03, rng)
    index = NearestTriangle(head.vertices, head.triangles)
    full = index.query(pts)
    capped = index.query(pts, max_distance=0.025)
    near = full.distance <= 0.025
    np.testing.assert_allclose(capped.distance[near], full.distance[near], atol=1e-12)
    assert np.all(capped.distance[~near] > 0.025)
