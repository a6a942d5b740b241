"""The skip of samples far from the mesh: the voxel band is conservative and its coarse-to-fine
build marks exactly what a dense test marks; marching keeps exactly the samples within the
threshold (brute force over every sample), mapped by either deformation; occluded samples are
exactly those that start beyond t_hit + ε / sin θ, which keeps what a flat t_hit + ε wrongly
dropped at grazing rays; dropped samples contribute nothing to the composite."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from nerf_edu.avatar.band import MIN_GRAZING_SIN, BandGrid, march_rays, occlusion_bound
from nerf_edu.avatar.bvh import MeshBVH, make_bvh
from nerf_edu.avatar.deform import (
    blend_triangles,
    insta_frames,
    map_directions,
    map_directions_insta,
    map_points,
    map_points_insta,
    triangle_adjacency,
    triangle_frames,
)
from nerf_edu.avatar.field import AvatarField, render_samples
from nerf_edu.avatar.nearest import nearest_triangle_brute
from nerf_edu.render.composite import composite
from nerf_edu.render.rays import Intrinsics, pixel_rays, ray_aabb


@pytest.fixture(scope="module")
def sphere_frame():
    """A canonical sphere (radius 8 cm), its deformed version (stretched, shifted), and a fan
    of 60 rays from a camera 0.5 m in front."""
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.08)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    deformed = v * np.array([1.1, 0.9, 1.0]) + np.array([0.01, 0.0, 0.0])
    index = MeshBVH(deformed, f)
    rng = np.random.default_rng(0)
    target = rng.uniform(-0.12, 0.12, size=(60, 3)) * np.array([1, 1, 0])
    o = np.tile([[0.0, 0.0, 0.5]], (60, 1))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return v, f, deformed, index, torch.from_numpy(o), torch.from_numpy(d)


def _dense_band(index, vertices, threshold, cell, levels):
    """Every fine cube tested directly (the reference for the coarse-to-fine build)."""
    grid = BandGrid.build(index, vertices, threshold, cell=cell, levels=levels)
    shape = grid.occupied.shape
    ijk = torch.stack(torch.meshgrid(*(torch.arange(n) for n in shape), indexing="ij"),
                      -1).reshape(-1, 3)
    centres = grid.origin + (ijk.double() + 0.5) * cell
    _, dist = index.nearest(centres)
    dense = (dist <= threshold + 0.5 * math.sqrt(3) * cell).reshape(shape)
    return grid, dense


@pytest.mark.parametrize("levels", [0, 1, 3])
def test_coarse_to_fine_build_marks_what_the_dense_test_marks(sphere_frame, levels):
    _, _, deformed, index, _, _ = sphere_frame
    grid, dense = _dense_band(index, deformed, 0.02, 0.008, levels)
    assert torch.equal(grid.occupied, dense)
    if levels:  # the coarse levels saved queries
        assert grid.n_queries < dense.numel()


def test_band_is_conservative_and_tight(sphere_frame):
    _, f, deformed, index, _, _ = sphere_frame
    cell, eps = 0.006, 0.025
    grid = BandGrid.build(index, deformed, eps, cell=cell)
    rng = np.random.default_rng(1)
    p = rng.uniform(-0.15, 0.15, size=(4000, 3))
    dist = nearest_triangle_brute(p, deformed, f).distance
    marked = grid.contains(torch.from_numpy(p)).numpy()
    assert marked[dist <= eps].all()  # never loses a point of the band
    assert not marked[dist > eps + math.sqrt(3) * cell].any()  # and is tight to a cube
    assert (~marked).sum() > 0


@settings(max_examples=25, deadline=None)
@given(st.floats(0.002, 0.03), st.floats(0.004, 0.03), st.integers(0, 3),
       st.integers(0, 2**31 - 1))
def test_band_never_loses_a_point_within_the_threshold(threshold, cell, levels, seed):
    """Property (the Lipschitz bound): whatever the cube size, threshold and number of coarse
    levels, every point within the threshold of the mesh lies in a marked cube."""
    s = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    grid = BandGrid.build(MeshBVH(v, f), v, threshold, cell=cell, levels=levels)
    rng = np.random.default_rng(seed)
    tri = rng.integers(0, len(f), 500)
    w = rng.dirichlet([1, 1, 1], 500)
    surface = (v[f[tri]] * w[..., None]).sum(1)
    n = rng.normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    p = surface + n * rng.uniform(0, threshold, size=(500, 1))
    assert bool(grid.contains(torch.from_numpy(p)).all())


def _all_samples(o, d, grid, n):
    near, far, hit = ray_aabb(o, d, grid.lo, grid.hi)
    u = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    t = near[:, None] + (far - near)[:, None] * u
    return (o[:, None] + t[..., None] * d[:, None]).reshape(-1, 3), hit


def test_kept_samples_are_exactly_those_within_the_threshold(sphere_frame):
    v, f, deformed, index, o, d = sphere_frame
    grid = BandGrid.build(index, deformed, 0.02)
    canonical = triangle_frames(torch.from_numpy(v), torch.from_numpy(f))
    s = march_rays(o, d, index, grid, torch.from_numpy(deformed), torch.from_numpy(f),
                   canonical, n_samples=40, threshold=0.02, occlusion=False)
    # brute force over every sample of every ray
    p, hit = _all_samples(o, d, grid, 40)
    ref = nearest_triangle_brute(p.numpy(), deformed, f)
    within = torch.from_numpy(ref.distance.reshape(60, 40) <= 0.02) & hit[:, None]
    assert s.n_kept == int(within.sum()) and s.n_samples == 60 * 40
    assert s.n_kept <= s.n_candidates < s.n_samples
    rays, counts = torch.unique_consecutive(s.ray_indices, return_counts=True)
    expected_rays = torch.nonzero(within.any(1)).flatten()
    assert rays.tolist() == expected_rays.tolist()
    assert counts.tolist() == within.sum(1)[expected_rays].tolist()
    # the canonical map through the (brute-force) nearest triangle, where it is unique (on a
    # Voronoi boundary between two triangles either one is the nearest, and their maps differ)
    pts = p.reshape(60, 40, 3)[within]
    tri = torch.from_numpy(ref.triangle.reshape(60, 40)[within.numpy()])
    corners = deformed[f]
    from nerf_edu.avatar.nearest import closest_point_on_triangle

    q, _ = closest_point_on_triangle(pts.numpy()[:, None], corners[None, :, 0],
                                     corners[None, :, 1], corners[None, :, 2])
    all_d = np.sort(np.linalg.norm(q - pts.numpy()[:, None], axis=-1), axis=1)
    unique = torch.from_numpy(all_d[:, 1] - all_d[:, 0] > 1e-9)
    assert float(unique.float().mean()) > 0.8
    fd = triangle_frames(torch.from_numpy(deformed), torch.from_numpy(f))
    dirs = d[:, None].expand(60, 40, 3)[within]
    expected = map_points(pts, tri, fd, canonical).float()
    torch.testing.assert_close(s.points[unique], expected[unique], rtol=0, atol=1e-6)
    torch.testing.assert_close(s.directions[unique],
                               map_directions(dirs, tri, fd, canonical).float()[unique],
                               rtol=0, atol=1e-6)
    torch.testing.assert_close(s.directions.norm(dim=-1), torch.ones(s.n_kept))
    assert bool((s.t_ends > s.t_starts).all())


def test_jittered_samples_stay_in_their_segments(sphere_frame):
    _, f, deformed, index, o, d = sphere_frame
    grid = BandGrid.build(index, deformed, 0.02)
    xi = torch.rand(60, 32, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    s = march_rays(o, d, index, grid, torch.from_numpy(deformed), torch.from_numpy(f), None,
                   n_samples=32, threshold=0.02, jitter=xi, occlusion=False)
    # static (no canonical frames): the points are the world points o + t d
    t = ((s.points.double() - o[s.ray_indices]) * d[s.ray_indices]).sum(-1)
    assert bool((t >= s.t_starts.double() - 1e-6).all() and (t <= s.t_ends.double() + 1e-6).all())
    dist = nearest_triangle_brute(s.points.double().numpy(), deformed, f).distance
    assert dist.max() <= 0.02 + 1e-6


def test_occlusion_keeps_only_what_lies_before_the_first_hit(sphere_frame):
    v, f, deformed, index, o, d = sphere_frame
    grid = BandGrid.build(index, deformed, 0.02)
    args = (o, d, index, grid, torch.from_numpy(deformed), torch.from_numpy(f), None)
    hit_t, hit_tri = index.first_hit_triangle(o, d)
    torch.testing.assert_close(hit_t, index.first_hit(o, d))
    assert bool(torch.isfinite(hit_t).any()) and bool(torch.isinf(hit_t).any())
    assert torch.equal(torch.isinf(hit_t), hit_tri < 0)
    bound = occlusion_bound(hit_t, hit_tri, d, torch.from_numpy(deformed), torch.from_numpy(f),
                            0.02)
    hit = torch.isfinite(hit_t)
    assert bool((bound[hit] >= hit_t[hit] + 0.02).all())  # never below the flat cut
    assert torch.equal(torch.isinf(bound), ~hit)
    s = march_rays(*args, n_samples=64, threshold=0.02, occlusion=True)
    assert bool((s.t_starts.double() <= bound[s.ray_indices] + 1e-6).all())
    # rays that miss the sphere keep exactly what they keep without the occlusion skip
    full = march_rays(*args, n_samples=64, threshold=0.02, occlusion=False)
    miss = torch.isinf(hit_t)
    keep = miss[full.ray_indices]
    keep_occ = miss[s.ray_indices]
    torch.testing.assert_close(s.points[keep_occ], full.points[keep])
    # and the sphere's far side is gone: fewer samples in all
    assert s.n_kept < full.n_kept


def test_pixel_box_holds_every_ray_that_keeps_a_sample():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.08)
    v, f = np.asarray(s.vertices) + [0.03, -0.02, 0.0], np.asarray(s.faces)
    index = MeshBVH(v, f)
    grid = BandGrid.build(index, v, 0.025)
    K = Intrinsics(fx=60.0, fy=60.0, cx=24.0, cy=24.0, w=48, h=48)
    c2w = np.eye(4)
    c2w[:3, 3] = [0.0, 0.0, 0.6]
    x0, y0, x1, y1 = grid.pixel_box(K, c2w)
    assert 0 < x0 < x1 < 48 and 0 < y0 < y1 < 48  # the sphere does not fill the image
    o, dirs = pixel_rays(K, torch.from_numpy(c2w))
    samples = march_rays(o.reshape(-1, 3), dirs.reshape(-1, 3), index, grid,
                         torch.from_numpy(v), torch.from_numpy(f), None, n_samples=24)
    rays = torch.unique(samples.ray_indices)
    x, y = rays % 48, rays // 48
    assert bool(((x >= x0) & (x < x1) & (y >= y0) & (y < y1)).all())


def test_dropped_samples_contribute_nothing(sphere_frame):
    """The packed render of the kept samples equals the render of every sample on the rays
    with σ = 0 at the dropped ones: a dropped sample changes nothing."""
    v, f, deformed, index, o, d = sphere_frame
    grid = BandGrid.build(index, deformed, 0.02)
    canonical = triangle_frames(torch.from_numpy(v), torch.from_numpy(f))
    s = march_rays(o, d, index, grid, torch.from_numpy(deformed), torch.from_numpy(f),
                   canonical, n_samples=40, threshold=0.02)
    torch.manual_seed(0)
    field = AvatarField.from_config({
        "encoding": {"otype": "HashGrid", "n_levels": 4, "n_features_per_level": 2,
                     "log2_hashmap_size": 10, "base_resolution": 4, "per_level_scale": 2.0},
        "aabb": [[-0.1, -0.1, -0.1], [0.1, 0.1, 0.1]], "expression": "everywhere"})
    e = torch.rand(16)
    packed = render_samples(field, s, e, background=1.0)
    with torch.no_grad():
        out = field(s.points, s.directions, e)
    sigma = torch.zeros(s.n_rays, 40)
    color = torch.rand(s.n_rays, 40, 3)  # any colour at dropped samples
    deltas = torch.full((s.n_rays, 40), 0.003)
    rays, counts = torch.unique_consecutive(s.ray_indices, return_counts=True)
    slot = torch.cat([torch.arange(int(c)) for c in counts])
    sigma[s.ray_indices, slot] = out.sigma
    color[s.ray_indices, slot] = out.rgb
    deltas[s.ray_indices, slot] = s.deltas
    dense = composite(sigma, color, deltas, background=1.0)
    torch.testing.assert_close(packed.rgb.detach(), dense.rgb, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(packed.opacity.detach(), dense.opacity, rtol=1e-5, atol=1e-6)
    empty = torch.ones(s.n_rays, dtype=torch.bool)
    empty[rays] = False
    assert bool(empty.any())
    assert bool((packed.rgb[empty] == 1.0).all()) and bool((packed.opacity[empty] == 0).all())
    # per-ray expressions (R, K) give the same as one expression for all
    per_ray = render_samples(field, s, e.expand(s.n_rays, 16), background=1.0)
    torch.testing.assert_close(per_ray.rgb, packed.rgb)


def test_insta_deformation_maps_the_kept_samples_through_the_blend(sphere_frame):
    """The same samples as the affine map keeps (the skip does not depend on the map), mapped
    by INSTA's blend through the brute-force nearest triangle and its neighbours."""
    v, f, deformed, index, o, d = sphere_frame
    grid = BandGrid.build(index, deformed, 0.02)
    canonical = insta_frames(torch.from_numpy(v), torch.from_numpy(f))
    adjacency = torch.from_numpy(triangle_adjacency(f))
    args = (o, d, index, grid, torch.from_numpy(deformed), torch.from_numpy(f))
    s = march_rays(*args, canonical, n_samples=40, threshold=0.02, deformation="insta",
                   adjacency=adjacency)
    affine = march_rays(*args, triangle_frames(torch.from_numpy(v), torch.from_numpy(f)),
                        n_samples=40, threshold=0.02)
    assert torch.equal(s.ray_indices, affine.ray_indices)
    assert torch.equal(s.t_starts, affine.t_starts)
    world = march_rays(*args, None, n_samples=40, threshold=0.02)
    ref = nearest_triangle_brute(world.points.double().numpy(), deformed, f)
    fd = insta_frames(torch.from_numpy(deformed), torch.from_numpy(f),
                      canonical_area=canonical.area)
    ids = blend_triangles(torch.from_numpy(ref.triangle), adjacency)
    expected = map_points_insta(world.points.double(), ids, fd, canonical).float()
    expected_d = map_directions_insta(d[world.ray_indices], world.points.double(), ids, fd,
                                      canonical).float()
    # where the nearest triangle is unique (outside a convex mesh, the regions over its edges
    # and vertices are ties, and either triangle is the nearest); the float32 world points
    # stand 1e-8 from march_rays' float64 ones, hence the margin and the tolerance
    from nerf_edu.avatar.nearest import closest_point_on_triangle

    pts = world.points.double().numpy()[:, None]
    corners = deformed[f]
    q, _ = closest_point_on_triangle(pts, corners[None, :, 0], corners[None, :, 1],
                                     corners[None, :, 2])
    all_d = np.sort(np.linalg.norm(q - pts, axis=-1), axis=1)
    unique = torch.from_numpy(all_d[:, 1] - all_d[:, 0] > 1e-6)
    assert float(unique.float().mean()) > 0.7
    torch.testing.assert_close(s.points[unique], expected[unique], rtol=0, atol=1e-5)
    torch.testing.assert_close(s.directions[unique], expected_d[unique], rtol=0, atol=1e-5)
    torch.testing.assert_close(s.directions.norm(dim=-1), torch.ones(s.n_kept))
    assert (s.points - affine.points).norm(dim=-1).max() > 1e-4  # a different map
    with pytest.raises(ValueError, match="adjacency"):
        march_rays(*args, canonical, deformation="insta")
    with pytest.raises(ValueError, match="deformation"):
        march_rays(*args, canonical, deformation="nearest")
    with pytest.raises(ValueError, match="triangle_frames"):
        march_rays(*args, canonical)  # similarity frames given to the affine map


def test_first_hit_triangle_holds_the_hit_point(sphere_frame):
    _, f, deformed, index, o, d = sphere_frame
    t, tri = index.first_hit_triangle(o, d)
    hit = tri >= 0
    x = (o + t[:, None] * d)[hit].numpy()
    corners = deformed[f[tri[hit].numpy()]]
    from nerf_edu.avatar.nearest import closest_point_on_triangle

    q, _ = closest_point_on_triangle(x, corners[:, 0], corners[:, 1], corners[:, 2])
    assert np.abs(q - x).max() < 1e-7  # libigl's t rounds to about 1e-8 of the distance
    kd = make_bvh(deformed, f, backend="kdtree")  # the fallback casts no rays: all misses
    t_kd, tri_kd = kd.first_hit_triangle(o, d)
    assert bool(torch.isinf(t_kd).all()) and bool((tri_kd == -1).all())
    assert bool(torch.isinf(kd.first_hit(o, d)).all())
    empty = index.first_hit_triangle(o[:0], d[:0])
    assert empty[0].shape == (0,) and empty[1].dtype == torch.int64


# --------------------------------------------------------------------------------------------
# The occlusion bound at grazing rays: a flat mesh, rays at angle θ to it
# --------------------------------------------------------------------------------------------

EPS = 0.025


@pytest.fixture(scope="module")
def flat_frame():
    """A 2 m square in the plane z = 0 (two triangles), its tree and band."""
    v = np.array([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    index = MeshBVH(v, f)
    return v, f, index, BandGrid.build(index, v, EPS, cell=0.02, levels=2)


def _grazing_ray(theta_deg, azimuth_deg=0.0, hit=(0.1, 0.05), t_hit=0.5):
    """A ray at θ to the plane z = 0 that meets it at ``hit`` after ``t_hit`` metres."""
    th, az = math.radians(theta_deg), math.radians(azimuth_deg)
    d = np.array([math.cos(th) * math.cos(az), math.cos(th) * math.sin(az), -math.sin(th)])
    o = np.array([hit[0], hit[1], 0.0]) - t_hit * d
    return torch.from_numpy(o[None]), torch.from_numpy(d[None])


def _march(frame, o, d, occlusion, n=400):
    v, f, index, grid = frame
    return march_rays(o, d, index, grid, torch.from_numpy(v), torch.from_numpy(f), None,
                      n_samples=n, threshold=EPS, occlusion=occlusion)


def test_grazing_ray_keeps_a_surface_below_the_mesh_that_a_flat_cut_drops(flat_frame):
    """At θ = 5° a true surface ε/2 below the mesh's plane is met (ε/2)/sin θ = 5.7 ε behind
    the hit: the flat cut t_hit + ε drops the samples there, t_hit + ε/sin θ keeps them."""
    theta, t_hit = 5.0, 0.5
    o, d = _grazing_ray(theta, t_hit=t_hit)
    t_true = t_hit + 0.5 * EPS / math.sin(math.radians(theta))  # o + t d on z = -ε/2
    assert float((o + t_true * d)[0, 2]) == pytest.approx(-0.5 * EPS, abs=1e-15)
    full = _march(flat_frame, o, d, occlusion=False)
    new = _march(flat_frame, o, d, occlusion=True)
    old_keep = full.t_starts.double() <= t_hit + EPS  # the old, flat rule
    at_surface = (full.t_starts.double() <= t_true) & (full.t_ends.double() > t_true)
    assert int(at_surface.sum()) == 1
    assert not bool(old_keep[at_surface].any())  # the flat cut loses the true surface
    assert bool((new.t_starts.double() <= t_true).any() & (new.t_ends.double() > t_true).any())
    # exactly the samples that start before t_hit + ε / sin θ (sin θ exact: n̂ = ẑ)
    bound = t_hit + EPS / math.sin(math.radians(theta))
    expected = full.t_starts.double() <= bound
    assert new.n_kept == int(expected.sum()) > int(old_keep.sum())
    torch.testing.assert_close(new.t_starts, full.t_starts[expected])


def test_head_on_ray_cuts_where_the_flat_rule_cut():
    """Two parallel sheets 10 cm apart, a ray along the normal (sin θ = 1): the bound is the
    flat t_hit + ε, and the second sheet's samples are skipped."""
    sheet = np.array([[-0.3, -0.3, 0], [0.3, -0.3, 0], [0.3, 0.3, 0], [-0.3, 0.3, 0]])
    v = np.concatenate([sheet, sheet - [0, 0, 0.1]])
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]])
    index = MeshBVH(v, f)
    frame = (v, f, index, BandGrid.build(index, v, EPS, cell=0.02, levels=2))
    o, d = _grazing_ray(90.0, t_hit=0.5)
    full = _march(frame, o, d, occlusion=False)
    new = _march(frame, o, d, occlusion=True)
    keep = full.t_starts.double() <= 0.5 + EPS
    assert 0 < new.n_kept == int(keep.sum()) < full.n_kept
    torch.testing.assert_close(new.t_starts, full.t_starts[keep])
    assert not bool((new.t_starts > 0.5 + 0.1 - EPS).any())  # the second sheet is hidden


@settings(max_examples=30, deadline=None)
@given(st.floats(0.2, 90.0), st.floats(0.0, 360.0), st.floats(-0.3, 0.3), st.floats(0.3, 0.8))
def test_the_bound_never_keeps_fewer_samples_than_the_flat_rule(flat_frame, theta, azimuth,
                                                                x, t_hit):
    """Property: at every angle the kept samples include those of the flat rule t_hit + ε,
    and are those that start before t_hit + ε / max(sin θ, sin θ_min)."""
    o, d = _grazing_ray(theta, azimuth, hit=(x, -x / 2), t_hit=t_hit)
    full = _march(flat_frame, o, d, occlusion=False, n=200)
    new = _march(flat_frame, o, d, occlusion=True, n=200)
    t_hit_cast = float(flat_frame[2].first_hit(o, d)[0])
    assert t_hit_cast == pytest.approx(t_hit, abs=1e-6)  # libigl: about 1e-8 relative
    old = full.t_starts.double() <= t_hit_cast + EPS
    assert new.n_kept >= int(old.sum())
    assert set(full.t_starts[old].tolist()) <= set(new.t_starts.tolist())
    sin = max(math.sin(math.radians(theta)), MIN_GRAZING_SIN)
    expected = full.t_starts.double() <= t_hit_cast + EPS / sin
    margin = (full.t_starts.double() - (t_hit_cast + EPS / sin)).abs() > 1e-9
    assert torch.equal(torch.isin(full.t_starts, new.t_starts)[margin], expected[margin])


def test_occlusion_skips_the_far_side_of_a_closed_sphere_at_normal_incidence():
    """Rays aimed at the centre of a closed sphere (radius 8 cm) meet it head-on (sin θ ≈ 1):
    nothing is kept beyond t_hit + ε (up to the facets' tilt), and the far side's band —
    kept without occlusion — is skipped."""
    s = trimesh.creation.icosphere(subdivisions=4, radius=0.08)
    v, f = np.asarray(s.vertices), np.asarray(s.faces)
    index = MeshBVH(v, f)
    grid = BandGrid.build(index, v, EPS)
    rng = np.random.default_rng(4)
    o = torch.from_numpy(np.array([0.0, 0, 0.5]) + rng.normal(scale=0.005, size=(20, 3)))
    d = -o / o.norm(dim=-1, keepdim=True)
    args = (o, d, index, grid, torch.from_numpy(v), torch.from_numpy(f), None)
    full = march_rays(*args, n_samples=128, threshold=EPS, occlusion=False)
    occ = march_rays(*args, n_samples=128, threshold=EPS, occlusion=True)
    t_hit, tri = index.first_hit_triangle(o, d)
    assert bool((tri >= 0).all())
    far = 0.5 + 0.08 - EPS  # the far side's band starts about here
    assert bool((full.t_starts.double() > far).any())
    assert not bool((occ.t_starts.double() > far).any())
    reach = occ.t_starts.double() - t_hit[occ.ray_indices]
    assert float(reach.max()) <= EPS * 1.01  # facets tilt the normal by < 8°: sin θ > 0.99
    assert occ.n_kept < full.n_kept


def test_frame_store_passes_the_deformation_through(tmp_path):
    from nerf_edu.avatar.frames import FrameStore
    from nerf_edu.avatar.insta import open_insta
    from nerf_edu.avatar.scene import make_head_scene

    root = make_head_scene(tmp_path / "data", size=16, n_frames=5, n_test=1, n_val=1,
                           subdivisions=3, show_progress=False)
    frames = open_insta(root, "train", load_seg=False, load_depth=False)
    store = FrameStore(frames, n_samples=16, deformation="insta")
    assert store.adjacency is not None and store.adjacency.shape == store.triangles.shape
    affine = store.with_options(deformation="affine")
    assert affine is not store and affine.adjacency is None
    assert affine._cache is store._cache  # the geometry does not depend on the map
    assert store.with_options(deformation="insta") is store
    pixels = store.random_pixels(0, 256, torch.Generator().manual_seed(0))
    a, b = store.march(0, pixels), affine.march(0, pixels)
    assert a.n_kept == b.n_kept > 0 and torch.equal(a.t_starts, b.t_starts)
    assert bool(torch.isfinite(a.points).all())
    torch.testing.assert_close(a.directions.norm(dim=-1), torch.ones(a.n_kept))
    with pytest.raises(ValueError, match="deformation"):
        FrameStore(frames, deformation="nearest")
