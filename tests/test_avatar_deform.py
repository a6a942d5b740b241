"""Canonical mapping through per-triangle frames: vertices, interior points and normal
offsets map exactly; directions are rotated; far samples are dropped. INSTA's blended map:
edge adjacency against brute force, weights, exactness under a similarity, boundary triangles;
the seams of both maps, measured."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from nerf_edu.avatar.bvh import MeshBVH
from nerf_edu.avatar.deform import (
    DEFORMATIONS,
    INSTA_BLEND_K,
    INSTA_DISTANCE_THRESHOLD_M,
    blend_matrices,
    blend_triangles,
    blend_weights,
    drop_far_samples,
    insta_frames,
    map_directions,
    map_directions_insta,
    map_points,
    map_points_insta,
    to_canonical,
    triangle_adjacency,
    triangle_frames,
)
from nerf_edu.avatar.head import euler_rotation, make_head
from nerf_edu.avatar.nearest import NearestTriangle
from nerf_edu.avatar.seams import canonical_map, sample_near_surface, seam_statistics


@pytest.fixture(scope="module")
def head_pair():
    head = make_head(0, subdivisions=4, eye_subdivisions=2)
    e = np.zeros(16)
    e[[0, 1, 11]] = [0.8, 0.5, 1.0]
    deformed = head.posed(e, euler_rotation([0.1, 0.3, -0.05]), [0.01, 0.0, -0.02])
    return head, deformed


def _local_points(vertices, triangles, ids, u, v, h):
    a, b, c = (vertices[triangles[ids, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return a + u[:, None] * (b - a) + v[:, None] * (c - a) + h[:, None] * n


def test_vertices_and_interior_points_map_to_canonical(head_pair):
    head, deformed = head_pair
    t = torch.as_tensor(head.triangles)
    fd = triangle_frames(torch.as_tensor(deformed), t)
    fc = triangle_frames(torch.as_tensor(head.vertices), t)
    rng = np.random.default_rng(0)
    ids = rng.integers(0, len(head.triangles), 3000)
    # Each vertex of each triangle (u, v) ∈ {(0,0), (1,0), (0,1)}, and interior points.
    corners = np.array([[0.0, 0], [1, 0], [0, 1]])
    uv = np.concatenate([corners, rng.dirichlet([1, 1, 1], 3000)[:, 1:]])
    uv = uv[np.arange(len(ids)) % len(uv)]
    p_d = _local_points(deformed, head.triangles, ids, uv[:, 0], uv[:, 1], np.zeros(len(ids)))
    p_c = _local_points(head.vertices, head.triangles, ids, uv[:, 0], uv[:, 1], np.zeros(len(ids)))
    got = map_points(torch.as_tensor(p_d), torch.as_tensor(ids), fd, fc).numpy()
    assert np.abs(got - p_c).max() < 1e-5
    assert np.abs(got - p_c).max() < 1e-12  # float64: exact up to rounding


def test_normal_offset_is_preserved(head_pair):
    head, deformed = head_pair
    t = torch.as_tensor(head.triangles)
    fd = triangle_frames(torch.as_tensor(deformed), t)
    fc = triangle_frames(torch.as_tensor(head.vertices), t)
    rng = np.random.default_rng(1)
    ids = rng.integers(0, len(head.triangles), 500)
    u, v = rng.dirichlet([1, 1, 1], 500)[:, 1:].T
    h = rng.uniform(-0.02, 0.02, 500)
    got = map_points(torch.as_tensor(_local_points(deformed, head.triangles, ids, u, v, h)),
                     torch.as_tensor(ids), fd, fc).numpy()
    want = _local_points(head.vertices, head.triangles, ids, u, v, h)
    assert np.abs(got - want).max() < 1e-12


@given(st.integers(0, 10_000), st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1))
def test_directions_are_rotated(seed, x, y, z):
    d = np.array([x, y, z])
    if np.linalg.norm(d) < 1e-3:
        return
    d /= np.linalg.norm(d)
    rng = np.random.default_rng(seed)
    tri = rng.normal(size=(3, 3))
    if np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0])) < 1e-2:
        return
    R = euler_rotation(rng.uniform(-np.pi, np.pi, 3))
    f = torch.tensor([[0, 1, 2]])
    fd = triangle_frames(torch.as_tensor(tri), f)
    fc = triangle_frames(torch.as_tensor(tri @ R.T + rng.normal(size=3)), f)
    got = map_directions(torch.as_tensor(d)[None], torch.tensor([0]), fd, fc).numpy()[0]
    # A rigidly moved triangle rotates directions by exactly its rotation.
    assert np.allclose(got, R @ d, atol=1e-10)
    assert np.linalg.norm(got) == pytest.approx(1.0, abs=1e-12)


def test_to_canonical_drops_far_samples(head_pair):
    head, deformed = head_pair
    t = torch.as_tensor(head.triangles)
    fd = triangle_frames(torch.as_tensor(deformed), t)
    fc = triangle_frames(torch.as_tensor(head.vertices), t)
    rng = np.random.default_rng(2)
    near = deformed[rng.integers(0, len(deformed), 300)]
    far = near + 0.2 * rng.normal(size=near.shape)
    pts = torch.as_tensor(np.concatenate([near, far]))
    dirs = torch.nn.functional.normalize(torch.as_tensor(rng.normal(size=pts.shape)), dim=-1)
    out = to_canonical(pts, dirs, NearestTriangle(deformed, head.triangles), fd, fc)
    expected_keep = out.distance <= INSTA_DISTANCE_THRESHOLD_M
    assert torch.equal(out.keep, expected_keep)
    assert out.dropped == pytest.approx(1 - expected_keep.double().mean().item())
    assert out.keep[:300].all() and 0 < out.dropped < 0.5
    # On-vertex samples land on their canonical vertex.
    vid = np.array([np.argmin(np.linalg.norm(deformed - p, axis=1)) for p in near[:20]])
    assert np.abs(out.points[:20].numpy() - head.vertices[vid]).max() < 1e-10


def test_drop_far_samples_and_errors():
    keep, dropped = drop_far_samples(torch.tensor([0.0, 0.02, 0.026]), 0.025)
    assert keep.tolist() == [True, True, False] and dropped == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="threshold"):
        drop_far_samples(torch.zeros(3), 0.0)
    with pytest.raises(ValueError, match="degenerate"):
        collinear = torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
        triangle_frames(collinear, torch.tensor([[0, 1, 2]]))


# --------------------------------------------------------------------------------------------
# INSTA's map: similarity frames blended over the nearest triangle and its neighbours
# --------------------------------------------------------------------------------------------


def _adjacency_brute(triangles):
    """For every triangle and edge (t_k, t_k+1): the one other triangle holding both
    vertices, -1 if none or more than one."""
    out = np.full((len(triangles), 3), -1)
    sets = [set(t) for t in triangles.tolist()]
    for f, t in enumerate(triangles.tolist()):
        for k in range(3):
            edge = {t[k], t[(k + 1) % 3]}
            others = [g for g, s in enumerate(sets) if g != f and edge <= s]
            if len(others) == 1:
                out[f, k] = others[0]
    return out


def test_triangle_adjacency_matches_brute_force():
    s = trimesh.creation.icosphere(subdivisions=2)
    f = np.asarray(s.faces)
    adj = triangle_adjacency(f)
    assert adj.dtype == np.int64 and adj.shape == f.shape
    np.testing.assert_array_equal(adj, _adjacency_brute(f))
    assert (adj >= 0).all()  # closed: every edge has two sides
    # an open mesh (a band of the sphere cut away) has boundary edges
    keep = np.asarray(s.vertices)[f].mean(1)[:, 2] < 0.5
    open_f = f[keep]
    adj = triangle_adjacency(open_f)
    np.testing.assert_array_equal(adj, _adjacency_brute(open_f))
    assert (adj == -1).any()
    # a non-manifold edge (three triangles on edge 0-1) gives no neighbour on it
    fan = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [1, 2, 5]])
    np.testing.assert_array_equal(triangle_adjacency(fan), _adjacency_brute(fan))
    assert triangle_adjacency(fan)[:3, 0].tolist() == [-1, -1, -1]
    with pytest.raises(ValueError, match="triangles"):
        triangle_adjacency(np.zeros((3, 2), dtype=int))


@settings(max_examples=20)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.6))
def test_triangle_adjacency_of_random_submeshes(seed, drop):
    """Property: whichever triangles are removed, the sorted-key adjacency is brute force's."""
    f = np.asarray(trimesh.creation.icosphere(subdivisions=1).faces)
    rng = np.random.default_rng(seed)
    sub = f[rng.random(len(f)) >= drop]
    if len(sub):
        np.testing.assert_array_equal(triangle_adjacency(sub), _adjacency_brute(sub))


def test_insta_frames_are_right_handed_tangent_frames(head_pair):
    head, _ = head_pair
    v, f = head.vertices, head.triangles
    fr = insta_frames(torch.as_tensor(v), torch.as_tensor(f))
    r = fr.rotation.numpy()
    eye = np.broadcast_to(np.eye(3), r.shape)
    np.testing.assert_allclose(r.transpose(0, 2, 1) @ r, eye, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    np.testing.assert_allclose(r[:, :, 2], n / np.linalg.norm(n, axis=1, keepdims=True),
                               atol=1e-12)
    e1 = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    np.testing.assert_allclose(r[:, :, 0], -e1, atol=1e-12)  # the tangent: along -(b - a)
    np.testing.assert_allclose(fr.area.numpy(), 0.5 * np.linalg.norm(n, axis=1), rtol=1e-12)
    np.testing.assert_allclose(fr.centroid.numpy(), (a + b + c) / 3, atol=1e-15)
    np.testing.assert_array_equal(fr.scale.numpy(), 1.0)
    m = fr.matrix.numpy()
    np.testing.assert_allclose(m[:, :3, :3], r)
    np.testing.assert_allclose(m[:, :3, 3], a)
    assert (m[:, 3] == [0, 0, 0, 1]).all()
    with pytest.raises(ValueError, match="canonical_area"):
        insta_frames(torch.as_tensor(v), torch.as_tensor(f), canonical_area=fr.area[:-1])
    with pytest.raises(ValueError, match="degenerate"):
        insta_frames(torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]), torch.tensor([[0, 1, 2]]))


@settings(max_examples=20)
@given(st.integers(0, 2**31 - 1), st.integers(0, 50), st.integers(0, 3))
def test_blend_weights_are_the_normalised_exponentials(seed, n_points, n_missing):
    """Property: the weights are brute force's e^(-k|c - p|), normalised, 0 at a missing
    neighbour (a boundary edge), summing to 1."""
    rng = np.random.default_rng(seed)
    centroid = torch.as_tensor(rng.normal(scale=0.05, size=(30, 3)))
    p = torch.as_tensor(rng.normal(scale=0.05, size=(n_points, 3)))
    ids = torch.as_tensor(rng.integers(0, 30, size=(n_points, 4)))
    if n_missing:
        ids[:, 4 - n_missing:] = -1
    w = blend_weights(p, ids, centroid).numpy()
    dist = np.linalg.norm(centroid.numpy()[ids.clamp(min=0).numpy()] - p.numpy()[:, None], axis=-1)
    ref = np.exp(-np.array(INSTA_BLEND_K)[[0, 1, 1, 1]] * dist) * (ids.numpy() >= 0)
    ref /= ref.sum(1, keepdims=True)
    np.testing.assert_allclose(w, ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    assert (w[ids.numpy() < 0] == 0).all()


def _similarity(seed):
    rng = np.random.default_rng(seed)
    q = euler_rotation(rng.uniform(-np.pi, np.pi, 3))
    sigma = rng.uniform(0.6, 1.6)
    return q, sigma, rng.normal(scale=0.1, size=3)


@settings(max_examples=10)
@given(st.integers(0, 2**31 - 1))
def test_insta_map_is_exact_under_a_similarity(head_pair, seed):
    """A mesh moved by a similarity S (rotation, uniform scale, translation): every point near
    it maps to S⁻¹p and every direction to Qᵀd, to rounding in float64 — whatever the
    nearest triangle and the blend's weights."""
    head, _ = head_pair
    v, f = head.vertices, head.triangles
    q, sigma, shift = _similarity(seed)
    moved = sigma * v @ q.T + shift
    p = sample_near_surface(moved, f, 2000, height=INSTA_DISTANCE_THRESHOLD_M, seed=seed % 1000)
    canon = insta_frames(torch.as_tensor(v), torch.as_tensor(f))
    frames = insta_frames(torch.as_tensor(moved), torch.as_tensor(f), canonical_area=canon.area)
    np.testing.assert_allclose(frames.scale.numpy(), sigma, rtol=1e-12)
    tri, _ = MeshBVH(moved, f).nearest(torch.as_tensor(p))
    ids = blend_triangles(tri, triangle_adjacency(f))
    got = map_points_insta(torch.as_tensor(p), ids, frames, canon).numpy()
    want = (p - shift) @ q / sigma
    assert np.abs(got - want).max() < 1e-12
    d = np.random.default_rng(seed).normal(size=p.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    got_d = map_directions_insta(torch.as_tensor(d), torch.as_tensor(p), ids, frames,
                                 canon).numpy()
    assert np.abs(got_d - d @ q).max() < 1e-12
    # INSTA's released area ratio as the scale (s = σ², not σ) is off by a factor σ
    wrong = frames._replace(scale=frames.scale**2)
    err = np.abs(map_points_insta(torch.as_tensor(p), ids, wrong, canon).numpy() - want).max()
    if abs(sigma - 1) > 0.1:
        assert err > 1e-4


def test_insta_map_of_a_boundary_triangle():
    """A single triangle (all three neighbours -1) and the rim of an open mesh: the blend
    runs over what exists; a rigidly moved triangle maps exactly, like the affine map."""
    v = np.array([[0.0, 0, 0], [0.03, 0, 0], [0.0, 0.02, 0.005]])
    f = np.array([[0, 1, 2]])
    q, _, shift = _similarity(7)
    moved = v @ q.T + shift
    adj = triangle_adjacency(f)
    assert adj.tolist() == [[-1, -1, -1]]
    canon = insta_frames(torch.as_tensor(v), torch.as_tensor(f))
    frames = insta_frames(torch.as_tensor(moved), torch.as_tensor(f), canonical_area=canon.area)
    rng = np.random.default_rng(3)
    p = torch.as_tensor(moved[0] + rng.normal(scale=0.02, size=(100, 3)))
    ids = blend_triangles(torch.zeros(100, dtype=torch.long), adj)
    w = blend_weights(p, ids, frames.centroid)
    assert (w[:, 0] == 1).all() and (w[:, 1:] == 0).all()
    got = map_points_insta(p, ids, frames, canon)
    affine = map_points(p, torch.zeros(100, dtype=torch.long),
                        triangle_frames(torch.as_tensor(moved), torch.as_tensor(f)),
                        triangle_frames(torch.as_tensor(v), torch.as_tensor(f)))
    torch.testing.assert_close(got, affine, rtol=0, atol=1e-14)
    # the rim of an open sphere: triangles with a missing neighbour map finitely, and exactly
    # under a similarity
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.08)
    sv, sf = np.asarray(s.vertices), np.asarray(s.faces)
    sf = sf[sv[sf].mean(1)[:, 2] < 0.04]
    adj = triangle_adjacency(sf)
    rim = np.nonzero((adj < 0).any(1))[0]
    assert len(rim) > 10
    q, sigma, shift = _similarity(11)
    moved = sigma * sv @ q.T + shift
    canon = insta_frames(torch.as_tensor(sv), torch.as_tensor(sf))
    frames = insta_frames(torch.as_tensor(moved), torch.as_tensor(sf), canonical_area=canon.area)
    corners = moved[sf[rim]]
    p = corners.mean(1) + rng.normal(scale=0.005, size=(len(rim), 3))
    ids = blend_triangles(torch.as_tensor(rim), adj)
    assert bool((ids < 0).any(1).all())
    got = map_points_insta(torch.as_tensor(p), ids, frames, canon).numpy()
    np.testing.assert_allclose(got, (p - shift) @ q / sigma, rtol=0, atol=1e-12)


def test_affine_and_insta_maps_agree_for_a_rigid_single_triangle():
    """Both maps are exact for a rigid motion; so on one triangle they are the same map."""
    rng = np.random.default_rng(5)
    v = rng.normal(scale=0.02, size=(3, 3))
    q, _, shift = _similarity(5)
    f = torch.tensor([[0, 1, 2]])
    moved = v @ q.T + shift
    p = torch.as_tensor(moved.mean(0) + rng.normal(scale=0.01, size=(50, 3)))
    zeros = torch.zeros(50, dtype=torch.long)
    canon = insta_frames(torch.as_tensor(v), f)
    insta = map_points_insta(p, blend_triangles(zeros, triangle_adjacency(f)),
                             insta_frames(torch.as_tensor(moved), f, canonical_area=canon.area),
                             canon)
    affine = map_points(p, zeros, triangle_frames(torch.as_tensor(moved), f),
                        triangle_frames(torch.as_tensor(v), f))
    torch.testing.assert_close(insta, affine, rtol=0, atol=1e-14)


# --------------------------------------------------------------------------------------------
# Seams: the jump of the map where the nearest triangle changes
# --------------------------------------------------------------------------------------------


def _hinge(fold):
    """Two triangles sharing the edge (0, ±2 cm, 0) on the y axis: flat in the canonical
    space; deformed, B turns rigidly up about the edge by ``fold`` radians (a valley above)."""
    half = 0.02
    canonical = np.array([[0.0, -half, 0], [0, half, 0], [-half, 0, 0], [half, 0, 0]])
    deformed = canonical.copy()
    deformed[3] = [half * np.cos(fold), 0, half * np.sin(fold)]
    return canonical, deformed, np.array([[0, 1, 2], [0, 3, 1]])


@pytest.mark.parametrize("height", [0.005, 0.01])
@pytest.mark.parametrize("y", [-0.004, 0.003])
def test_insta_blend_jumps_far_less_than_the_affine_map_across_a_fold(height, y):
    """A step δ across the boundary between the two triangles' nearest regions (the bisector
    plane of the valley): the affine map jumps by |T_A(x) - T_B(x)| (both triangles' maps at
    the crossing, brute force), a ratio of thousands at δ = 0.1 µm; the blend, over the same
    two triangles on both sides, only shifts its weights and jumps by a few per cent of that."""
    fold, delta = 0.5, 1e-7
    canonical, deformed, f = _hinge(fold)
    n_a, n_b = np.array([0.0, 0, 1]), np.array([-np.sin(fold), 0, np.cos(fold)])
    bisector = (n_a + n_b) / np.linalg.norm(n_a + n_b)
    across = (n_a - n_b) / np.linalg.norm(n_a - n_b)
    x = height * bisector + [0, y, 0]
    pts = np.stack([x - 0.5 * delta * across, x + 0.5 * delta * across])
    index = MeshBVH(deformed, f)
    ratio = {}
    for mode in ("affine", "insta"):
        mapped, tri = canonical_map(pts, deformed, canonical, f, deformation=mode, index=index)
        assert sorted(tri.tolist()) == [0, 1]  # the pair straddles the boundary
        ratio[mode] = float((mapped[1] - mapped[0]).norm()) / delta
    t = torch.from_numpy(f)
    both = map_points(torch.as_tensor(np.stack([x, x])), torch.tensor([0, 1]),
                      triangle_frames(torch.as_tensor(deformed), t),
                      triangle_frames(torch.as_tensor(canonical), t))
    jump = float((both[1] - both[0]).norm())
    assert ratio["affine"] == pytest.approx(jump / delta, rel=1e-3)
    assert ratio["affine"] > 1000
    assert ratio["insta"] < 0.1 * ratio["affine"]


def test_insta_blend_degenerates_when_neighbours_run_an_edge_the_same_way():
    """The tangent follows each triangle's first edge, so the blend depends on vertex order:
    two coplanar triangles whose first edges are the shared edge, run in opposite directions
    (A = (0, 1, 2), B = (1, 0, 3)), have opposite tangents and bitangents, and the blended
    3×3 block is [(w_A - w_B) t̂, (w_A - w_B) b̂, n̂]: singular values 1, |w_A - w_B|,
    |w_A - w_B| — near singular, since the weights are nearly equal at head scale."""
    canonical, _, _ = _hinge(0.0)
    f = np.array([[0, 1, 2], [1, 0, 3]])
    frames = insta_frames(torch.as_tensor(canonical), torch.as_tensor(f))
    torch.testing.assert_close(frames.rotation[1][:, :2], -frames.rotation[0][:, :2])
    p = torch.tensor([[-0.004, 0.003, 0.01]], dtype=torch.float64)
    ids = blend_triangles(torch.tensor([0]), triangle_adjacency(f))
    w = blend_weights(p, ids, frames.centroid)[0]
    m, _ = blend_matrices(p, ids, frames, frames)
    gap = float(w[0] - w[1:].sum())
    sv = torch.linalg.svdvals(m[0, :3, :3])
    torch.testing.assert_close(sv, torch.tensor([1.0, abs(gap), abs(gap)],
                                                dtype=torch.float64))
    assert abs(gap) < 0.05


def test_seam_statistics_of_a_scaled_and_a_stretched_sphere():
    """Uniform scale σ: INSTA's map is exactly S⁻¹, every jump ratio 1/σ, no seam; the affine
    map keeps normal offsets in metres, so off the surface neighbouring triangles disagree by
    h(1 - 1/σ)|n̂_A - n̂_B|: seams. A stretch (x by 1.15, y by 0.9) and a bend: on the surface
    the affine map is continuous (exact on every triangle), the blend of similarity frames is
    not exact there and jumps."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.08)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    scaled = 1.3 * v + 0.05
    p = sample_near_surface(scaled, f, 4000, height=INSTA_DISTANCE_THRESHOLD_M, seed=1)
    insta = seam_statistics(scaled, v, f, p, deformation="insta")
    affine = seam_statistics(scaled, v, f, p, deformation="affine")
    assert insta["max"] == pytest.approx(1 / 1.3, rel=1e-8)
    assert insta["median"] == pytest.approx(1 / 1.3, rel=1e-8) and insta["above"] == 0
    assert affine["crossed"] == insta["crossed"] > 0.005  # the same steps, the same regions
    assert affine["crossed_p99"] > 2 and affine["above"] > 0

    stretched = v * [1.15, 0.9, 1.0]
    stretched[:, 2] += 2.0 * v[:, 0] ** 2
    p = sample_near_surface(stretched, f, 4000, height=0.0, seed=2)
    affine = seam_statistics(stretched, v, f, p, deformation="affine")
    insta = seam_statistics(stretched, v, f, p, deformation="insta")
    assert affine["max"] < 1.5 and affine["above"] == 0  # the local stretch, no seam
    assert insta["crossed_median"] > 2 and insta["above"] > 0
    assert 0.8 < insta["median"] < 1.2  # away from the boundaries both are smooth
    with pytest.raises(ValueError, match="deformation"):
        seam_statistics(stretched, v, f, p, deformation="nearest")
    with pytest.raises(ValueError, match="delta"):
        seam_statistics(stretched, v, f, p, deformation="affine", delta=0.0)


def test_the_deformation_option():
    from nerf_edu.avatar.config import AvatarConfig
    from nerf_edu.avatar.train import store_options

    assert AvatarConfig().deformation == "affine"
    for mode in DEFORMATIONS:
        assert store_options(AvatarConfig(deformation=mode), "cpu")["deformation"] == mode
    with pytest.raises(ValueError, match="deformation"):
        AvatarConfig(deformation="nearest")
