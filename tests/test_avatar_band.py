"""The skip of samples far from the mesh: the voxel band is conservative and its coarse-to-fine
build marks exactly what a dense test marks; marching keeps exactly the samples within the
threshold (brute force over every sample); occluded samples are exactly those deeper than the
threshold behind the first hit; dropped samples contribute nothing to the composite."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from nerf_edu.avatar.band import BandGrid, march_rays
from nerf_edu.avatar.bvh import MeshBVH
from nerf_edu.avatar.deform import map_directions, map_points, triangle_frames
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
    hit_t = index.first_hit(o, d)
    assert bool(torch.isfinite(hit_t).any()) and bool(torch.isinf(hit_t).any())
    s = march_rays(*args, n_samples=64, threshold=0.02, occlusion=True)
    assert bool((s.t_starts.double() <= hit_t[s.ray_indices] + 0.02 + 1e-6).all())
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
