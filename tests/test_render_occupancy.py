"""Occupancy grid (instant-ngp's rule), cascades, marching, and early termination on packed
samples, against brute-force references."""

from __future__ import annotations

import math

import pytest
import torch

from nerf_edu.render.occupancy import (
    OccupancyGrid,
    march_rays,
    n_cascades_for,
    render_packed,
    terminate_packed,
)
from nerf_edu.render.packed import composite_packed, packed_transmittance

AABB = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
R = 8  # cells per axis; cascade 1's cell faces are cascade 0's (R divisible by 4)


def _blocky_density(seed: int = 0):
    """σ constant on every cell of cascade 1's lattice over [-2, 2]^3 (hence on cascade 0's
    cells too), zero in ~85% of them; 0 outside."""
    gen = torch.Generator().manual_seed(seed)
    table = torch.rand(R**3, generator=gen, dtype=torch.float64) * 200
    table[torch.rand(R**3, generator=gen) < 0.85] = 0.0

    def sigma(x: torch.Tensor) -> torch.Tensor:
        x = x.double()
        ijk = ((x + 2.0) / 4.0 * R).floor().long().clamp(0, R - 1)
        inside = (x.abs() < 2.0).all(-1)
        return table[ijk[:, 0] + R * (ijk[:, 1] + R * ijk[:, 2])] * inside

    return sigma


def test_cascade_count_and_boxes():
    assert [n_cascades_for(s) for s in (1, 1.5, 2, 4, 8, 16, 32)] == [1, 2, 2, 3, 4, 5, 6]
    grid = OccupancyGrid(AABB, resolution=R, n_cascades=3)
    assert grid.aabb.tolist() == [[-4.0] * 3, [4.0] * 3]
    points = torch.tensor([[0.5, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, -3.9, 0.0], [0.0, 0.0, 4.5]])
    cascade, cell, inside = grid.locate(points)
    assert cascade.tolist()[:3] == [0, 1, 2] and inside.tolist() == [True, True, True, False]
    # brute force: the cell of (1.5, 0, 0) in cascade 1 ([-2, 2], cell size 0.5)
    i, j, k = math.floor((1.5 + 2) / 0.5), math.floor(2 / 0.5), math.floor(2 / 0.5)
    assert cell[1].item() == i + R * (j + R * k)


def test_warmup_update_matches_brute_force_reference():
    """Every cell evaluated at one random point; the reference recomputes the same points
    cell by cell and thresholds σΔt at min(0.01, mean of cascade 0)."""
    sigma_fn, step = _blocky_density(), 0.01
    grid = OccupancyGrid(AABB, resolution=R, n_cascades=2)
    grid.update(0, sigma_fn, step, generator=torch.Generator().manual_seed(5))
    gen = torch.Generator().manual_seed(5)
    reference = torch.zeros(2, R**3)
    for k in range(2):
        u = torch.rand(R**3, 3, generator=gen)
        lo, size = -(2.0**k), 2.0 ** (k + 1)
        for c in range(R**3):
            ijk = torch.tensor([c % R, (c // R) % R, c // (R * R)], dtype=torch.float32)
            point = lo + (ijk + u[c]) / R * size
            reference[k, c] = float(sigma_fn(point[None])[0]) * step
    torch.testing.assert_close(grid.values, reference, rtol=1e-6, atol=0)
    threshold = min(0.01, float(reference[0].mean()))
    assert grid.threshold_value() == pytest.approx(threshold)
    assert torch.equal(grid.occupied, reference > threshold)


def test_never_drops_an_occupied_cell():
    """Reference: brute-force density on a 3×3×3 lattice of points inside every cell; each
    cell it marks occupied must be occupied in the grid, after warm-up and after later
    (fractional) updates."""
    sigma_fn, step = _blocky_density(1), 0.01
    grid = OccupancyGrid(AABB, resolution=R, n_cascades=2, warmup_steps=2)
    gen = torch.Generator().manual_seed(0)
    sub = (torch.stack(torch.meshgrid(*[torch.arange(3)] * 3, indexing="ij"), -1)
           .reshape(-1, 3).double() + 0.5) / 3
    for step_index in range(6):
        grid.update(step_index, sigma_fn, step, generator=gen)
        thr = grid.threshold_value()
        for k in range(2):
            lo, size = -(2.0**k), 2.0 ** (k + 1)
            cells = torch.arange(R**3)
            ijk = torch.stack([cells % R, (cells // R) % R, cells // (R * R)], -1).double()
            points = lo + (ijk[:, None, :] + sub[None]) / R * size  # (cells, 27, 3)
            ref = sigma_fn(points.reshape(-1, 3)).reshape(R**3, 27).amax(-1) * step > thr
            assert bool(ref.any())
            dropped = ref & ~grid.occupied[k]
            assert not bool(dropped.any()), f"update {step_index}, cascade {k}: {dropped.sum()}"


def test_decayed_max_and_fractional_updates():
    grid = OccupancyGrid(AABB, resolution=4, warmup_steps=1)
    grid.update(0, lambda x: torch.full((x.shape[0],), 50.0), 0.01)
    assert torch.allclose(grid.values, torch.full_like(grid.values, 0.5))
    stats = grid.update(1, lambda x: torch.zeros(x.shape[0]), 0.01)
    assert stats["cells_evaluated"] == 2 * (64 // 4)  # a quarter uniform + a quarter occupied
    assert torch.allclose(grid.values, torch.full_like(grid.values, 0.5 * 0.95))
    for s in range(2, 80):  # 0.5 · 0.95^n falls below 0.01 after 77 updates
        grid.update(s, lambda x: torch.zeros(x.shape[0]), 0.01)
    assert grid.fraction_occupied() == 0.0
    assert set(grid.state_dict()) >= {"values", "occupied", "n_updates"}


def _camera_rays(n: int = 64, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    origins = torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64).expand(n, 3)
    targets = (torch.rand(n, 3, generator=gen, dtype=torch.float64) - 0.5) * 2.5
    d = targets - origins
    d = d / d.norm(dim=-1, keepdim=True)
    return origins.contiguous(), d, torch.full((n,), 1.0, dtype=torch.float64), \
        torch.full((n,), 7.0, dtype=torch.float64)


def test_marching_keeps_exactly_the_samples_in_occupied_cells():
    sigma_fn = _blocky_density(2)
    grid = OccupancyGrid(AABB, resolution=R, n_cascades=2)
    grid.update(0, sigma_fn, 0.02)
    o, d, near, far = _camera_rays()
    everything = march_rays(o, d, near, far, 0.02)
    marched = march_rays(o, d, near, far, 0.02, grid)
    assert everything.n_samples == int(torch.ceil((far - near) / 0.02).sum())
    mids = o[everything.ray_indices] + d[everything.ray_indices] * everything.t_mid[:, None]
    # independent cell lookup: the smallest box [-2^k, 2^k]^3 holding the point, then its cell
    extent = mids.abs().amax(-1)
    k = torch.zeros_like(extent, dtype=torch.long)
    k[extent > 1.0] = 1
    inside = extent <= 2.0
    half = 2.0 ** k.double()
    ijk = ((mids + half[:, None]) / (2 * half[:, None]) * R).floor().long().clamp(0, R - 1)
    cell = ijk[:, 0] + R * (ijk[:, 1] + R * ijk[:, 2])
    reference = inside & grid.occupied[k.clamp(max=1), cell]
    expected = everything.select(reference)
    assert torch.equal(marched.ray_indices, expected.ray_indices)
    assert torch.equal(marched.t_starts, expected.t_starts)
    assert 0 < marched.n_samples < 0.5 * everything.n_samples


def _blocky_field(sigma_fn):
    def field(x, dirs):
        rgb = torch.stack([torch.sigmoid(x[:, 0]), torch.sigmoid(x[:, 1]),
                           torch.sigmoid(x[:, 2] + dirs[:, 2])], -1)
        return sigma_fn(x), rgb
    return field


def test_skipping_is_lossless_when_the_grid_is_exact():
    """σ constant per cell: an empty cell has σ = 0 everywhere, so the samples the grid
    leaves out contribute nothing and the image is the same to rounding."""
    sigma_fn = _blocky_density(3)
    field = _blocky_field(sigma_fn)
    grid = OccupancyGrid(AABB, resolution=R, n_cascades=2)
    grid.update(0, sigma_fn, 0.02)
    o, d, near, far = _camera_rays(seed=1)
    full = render_packed(field, o, d, near, far, step_size=0.02, epsilon=0.0, background=1.0)
    skip = render_packed(field, o, d, near, far, step_size=0.02, grid=grid, epsilon=0.0,
                         background=1.0)
    torch.testing.assert_close(skip.rgb, full.rgb, rtol=0, atol=1e-12)
    assert skip.samples_evaluated < 0.5 * full.samples_evaluated == 0.5 * full.samples_dense


def test_early_termination_packed_rule_and_bound():
    sigma_fn = _blocky_density(4)
    field = _blocky_field(sigma_fn)
    o, d, near, far = _camera_rays(seed=2)
    samples = march_rays(o, d, near, far, 0.02)
    mids = o[samples.ray_indices] + d[samples.ray_indices] * samples.t_mid[:, None]
    sigma = sigma_fn(mids)
    epsilon = 1e-2
    keep, evaluated = terminate_packed(lambda idx: sigma[idx], samples, epsilon, chunk=16)
    trans = packed_transmittance(sigma, samples.deltas, samples.ray_indices, samples.n_rays)
    assert torch.equal(keep, trans >= epsilon)
    assert keep.sum() <= evaluated < samples.n_samples  # terminated rays were not evaluated
    full = render_packed(field, o, d, near, far, step_size=0.02, epsilon=0.0, background=1.0)
    cut = render_packed(field, o, d, near, far, step_size=0.02, epsilon=epsilon, background=1.0)
    assert cut.samples_evaluated == int(keep.sum())
    # |C - C_eps| <= eps · max|c - c_bg| <= eps (colours and background in [0, 1])
    assert float((cut.rgb - full.rgb).abs().max()) <= epsilon
    _, rgb = field(mids, d[samples.ray_indices])
    assert torch.allclose(composite_packed(sigma, rgb, samples.t_starts, samples.t_ends,
                                           samples.ray_indices, samples.n_rays, 1.0).rgb,
                          full.rgb, atol=1e-12)


def test_bad_input():
    with pytest.raises(ValueError, match="aabb"):
        OccupancyGrid([[0, 0, 0], [0, 1, 1]])
    with pytest.raises(ValueError, match="step_size"):
        march_rays(torch.zeros(1, 3), torch.ones(1, 3), torch.zeros(1), torch.ones(1), 0.0)


def test_render_packed_image_matches_render_packed():
    from nerf_edu.render.occupancy import render_packed_image
    from nerf_edu.render.rays import ray_aabb

    field = _blocky_field(_blocky_density(5))
    o, d, _, _ = _camera_rays(n=12, seed=3)
    box = torch.tensor(AABB, dtype=torch.float64)
    out = render_packed_image(field, o.reshape(3, 4, 3), d.reshape(3, 4, 3), box,
                              step_size=0.05, epsilon=0.0, background=1.0, chunk=5)
    image, samples = out.rgb, out.samples
    near, far, _ = ray_aabb(o, d, box[0], box[1])
    near = near.clamp(min=0.05)
    flat = render_packed(field, o, d, near, torch.maximum(far, near), step_size=0.05,
                         epsilon=0.0, background=1.0)
    assert image.shape == (3, 4, 3) and samples == flat.samples_evaluated
    assert (out.samples_evaluated, out.samples_dense) == (flat.samples_evaluated,
                                                          flat.samples_dense)
    torch.testing.assert_close(image.reshape(12, 3), flat.rgb, rtol=0, atol=1e-12)


@pytest.mark.parametrize("cap", [1, 7, 40])
def test_sample_cap_keeps_every_kth_sample_widened_to_k_steps(cap):
    sigma_fn = _blocky_density(4)
    grid = OccupancyGrid(AABB, resolution=R, n_cascades=2)
    grid.update(0, sigma_fn, 0.02)
    o, d, near, far = _camera_rays()
    full = march_rays(o, d, near, far, 0.01, grid)
    capped = march_rays(o, d, near, far, 0.01, grid, max_samples=cap)
    n_full, n_capped = full.samples_per_ray(), capped.samples_per_ray()
    k = ((n_full + cap - 1) // cap).clamp(min=1)
    assert bool((n_capped <= cap).all()) and int(n_full.max()) > cap
    # every k-th kept sample of each ray (the middle one of the first k) ...
    assert torch.equal(n_capped, torch.where(n_full > 0, (n_full - (k - 1) // 2 + k - 1) // k,
                                             0))
    # ... at its own midpoint, widened to k steps: the same points, a coarser quadrature
    sel = torch.isin(full.t_mid * 1e6 + full.ray_indices * 1e9,
                     capped.t_mid * 1e6 + capped.ray_indices * 1e9)
    torch.testing.assert_close(full.t_mid[sel], capped.t_mid, rtol=0, atol=1e-6)
    torch.testing.assert_close(capped.deltas, (full.deltas[sel] * k[capped.ray_indices]),
                               rtol=0, atol=1e-6)
    # Σδ per ray within k steps of the uncapped one
    def total(s):
        return torch.zeros(s.n_rays, dtype=s.deltas.dtype).index_add_(0, s.ray_indices,
                                                                      s.deltas)
    assert bool(((total(capped) - total(full)).abs() <= k * 0.01 + 1e-5).all())
    # rays at or under the cap are left exactly as they were
    small = n_full <= cap
    keep_small = small[full.ray_indices]
    assert torch.equal(full.t_starts[keep_small], capped.t_starts[small[capped.ray_indices]])


def test_sample_cap_random_phase_is_seeded_and_stays_on_kept_samples():
    o, d, near, far = _camera_rays()
    draws = [march_rays(o, d, near, far, 0.01, max_samples=16,
                        generator=torch.Generator().manual_seed(s)) for s in (0, 0, 1)]
    assert torch.equal(draws[0].t_starts, draws[1].t_starts)
    assert not torch.equal(draws[0].t_starts, draws[2].t_starts)
    for s in draws:
        assert bool((s.samples_per_ray() <= 16).all())


def test_grid_coverage_counts_missed_cells_and_points():
    """A grid that knows the blocky density exactly misses nothing; the same grid with its
    occupied cells cleared misses every cell that matters and every point with σ > 0."""
    from nerf_edu.render.occupancy import grid_coverage

    blocky = _blocky_density(6)

    def sigma_fn(x):  # every occupied block well above the threshold (σΔt >= 1)
        s = blocky(x)
        return torch.where(s > 0, s + 50.0, s)

    grid = OccupancyGrid([[-2.0] * 3, [2.0] * 3], resolution=R)  # cells = the density's blocks
    grid.update(0, sigma_fn, 0.02)
    full = grid_coverage(grid, sigma_fn, 0.02, generator=torch.Generator().manual_seed(0))
    assert full["cells_that_matter"] == int(grid.occupied[0].sum()) > 0
    assert full["missed_cells"] == 0.0 and full["missed_points"] == 0.0
    grid.occupied.zero_()
    empty = grid_coverage(grid, sigma_fn, 0.02, generator=torch.Generator().manual_seed(0))
    assert empty["missed_cells"] == 1.0 and empty["missed_points"] == 1.0
