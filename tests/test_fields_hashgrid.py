"""HashGrid against a per-point, per-level, per-corner reference; gradcheck; collisions."""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from nerf_edu.fields.hashgrid import (
    HASH_IMPLEMENTATIONS,
    PRIMES,
    HashGrid,
    expected_collisions,
    growth_factor,
    hash_encode_reference,
    level_resolutions,
    spatial_hash,
    trilinear_weights,
)

# every test here runs on the fused kernels and on the torch reference (tests/conftest.py)
pytestmark = pytest.mark.usefixtures("kernel_path")

SMALL = {"otype": "HashGrid", "n_levels": 5, "n_features_per_level": 2, "log2_hashmap_size": 7,
         "base_resolution": 2, "per_level_scale": 1.8}


def _grid(config=SMALL, seed=0, **kwargs) -> HashGrid:
    grid = HashGrid.from_config(config, dtype=torch.float64, **kwargs)
    with torch.no_grad():
        grid.params.normal_(generator=torch.Generator().manual_seed(seed))
    return grid


def test_resolutions_follow_the_paper():
    b = growth_factor(16, 2048, 16)
    assert b == pytest.approx(math.exp((math.log(2048) - math.log(16)) / 15), rel=1e-15)
    res = level_resolutions(16, 16, b)
    assert res[0] == 16 and res[-1] == 2048
    assert res == [math.floor(16 * b**level * (1 + 1e-12)) for level in range(16)]
    grid = HashGrid(16, 2, 19, 16, finest_resolution=2048)
    assert grid.resolutions == res
    # dense exactly where the whole grid fits the table, and those are the coarse levels
    assert grid.dense_levels == [(n + 1) ** 3 <= 2**19 for n in res]
    assert grid.dense_levels == sorted(grid.dense_levels, reverse=True)
    assert grid.n_params() == 2 * sum(min(2**19, (n + 1) ** 3) for n in res)
    assert grid.memory_bytes() == 4 * grid.n_params()


@given(st.lists(st.integers(0, 2**20), min_size=3, max_size=3), st.integers(1, 32))
def test_spatial_hash_matches_python_integers(vertex, log2):
    expected = ((vertex[0] * PRIMES[0]) ^ (vertex[1] * PRIMES[1]) ^ (vertex[2] * PRIMES[2]))
    expected = (expected % 2**32) % 2**log2
    assert spatial_hash(torch.tensor([vertex]), log2).item() == expected


def test_trilinear_weights_sum_to_one_and_reproduce_linear_functions():
    frac = torch.rand(100, 3, dtype=torch.float64)
    w = trilinear_weights(frac)
    assert torch.allclose(w.sum(-1), torch.ones(100, dtype=torch.float64), atol=1e-15)
    corners = torch.tensor(list(itertools.product((0, 1), repeat=3)), dtype=torch.float64)
    corners = corners[:, [2, 1, 0]]  # x fastest, as corner_offsets
    # interpolating the corner coordinates gives back the point (linear precision)
    assert torch.allclose(w @ corners, frac, atol=1e-14)


@pytest.mark.parametrize("implementation", HASH_IMPLEMENTATIONS)
def test_forward_matches_reference(implementation):
    grid = _grid(implementation=implementation)
    assert grid.dense_levels[:2] == [True, True] and not grid.dense_levels[-1]
    points = torch.rand(40, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    points[0] = 0.0
    points[1] = 1.0
    points[2] = torch.tensor([0.5, 1.0, 0.0])
    points[3] = torch.tensor([-0.2, 1.3, 0.7])  # outside: clamped to the cube
    expected = hash_encode_reference(points, grid.level_tables(), grid.resolutions,
                                     grid.log2_hashmap_size)
    torch.testing.assert_close(grid(points), expected, rtol=0, atol=1e-13)


@given(
    n_levels=st.integers(1, 4),
    n_features=st.integers(1, 3),
    log2=st.integers(3, 10),
    base=st.integers(1, 9),
    scale=st.floats(1.0, 2.5),
    seed=st.integers(0, 2**16),
)
def test_forward_matches_reference_property(n_levels, n_features, log2, base, scale, seed):
    config = {"otype": "HashGrid", "n_levels": n_levels, "n_features_per_level": n_features,
              "log2_hashmap_size": log2, "base_resolution": base, "per_level_scale": scale}
    grid = _grid(config, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    points = torch.rand(6, 3, dtype=torch.float64, generator=gen)
    expected = hash_encode_reference(points, grid.level_tables(), grid.resolutions, log2)
    torch.testing.assert_close(grid(points), expected, rtol=0, atol=1e-13)


@pytest.mark.parametrize("log2", [12, 16, 20])
def test_large_coordinates_hash_like_uint32(log2):
    # resolutions up to 2^20: products x·π overflow 32 (and int32) bits and must wrap as uint32
    config = {"otype": "HashGrid", "n_levels": 3, "n_features_per_level": 1,
              "log2_hashmap_size": log2, "base_resolution": 2**10, "per_level_scale": 32.0}
    grid = HashGrid.from_config(config, dtype=torch.float64)
    points = torch.rand(30, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(8))
    index, _ = grid.corners(points)
    for p in range(30):
        for level, n in enumerate(grid.resolutions):
            base = [min(math.floor(float(c) * n), n - 1) for c in points[p]]
            for c in range(8):
                v = [base[0] + (c & 1), base[1] + (c >> 1 & 1), base[2] + (c >> 2 & 1)]
                h = ((v[0] * PRIMES[0]) ^ (v[1] * PRIMES[1]) ^ (v[2] * PRIMES[2])) % 2**32
                assert index[p, level, c].item() == grid.offsets[level] + h % 2**log2


def test_batch_shape_and_float32():
    grid = _grid()
    points = torch.rand(2, 3, 4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    out = grid(points)
    assert out.shape == (2, 3, 4, grid.out_dim)
    torch.testing.assert_close(out.reshape(-1, grid.out_dim), grid(points.reshape(-1, 3)))
    grid32 = HashGrid.from_config(SMALL)
    with torch.no_grad():
        grid32.params.copy_(grid.params.float())
    # float32 positions carry ~2^-24 · N of error into the weights, times |table| ~ 3
    torch.testing.assert_close(grid32(points.float()), out.float(), rtol=0, atol=2e-5)


@pytest.mark.parametrize("implementation", HASH_IMPLEMENTATIONS)
def test_gradcheck_table_and_points(implementation):
    grid = _grid(implementation=implementation)
    table = grid.params.detach().clone().requires_grad_()
    points = torch.rand(8, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    points.requires_grad_()

    def encode(params, x):
        return torch.func.functional_call(grid, {"params": params}, (x,))

    assert torch.autograd.gradcheck(encode, (table, points))


def test_scatter_backward_equals_autograd_and_sparse_equals_dense():
    points = torch.rand(300, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    upstream = torch.randn(300, 10, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    grads = {}
    for implementation, sparse in (("autograd", False), ("scatter", False), ("scatter", True),
                                   ("embedding_bag", False), ("embedding_bag", True)):
        grid = _grid(implementation=implementation, sparse_grad=sparse)
        x = points.clone().requires_grad_()
        (grid(x) * upstream).sum().backward()
        g = grid.params.grad
        assert g.is_sparse == sparse
        grads[implementation, sparse] = (g.to_dense() if sparse else g, x.grad)
    ref_table, ref_points = grads["autograd", False]
    for key, (g_table, g_points) in grads.items():
        torch.testing.assert_close(g_table, ref_table, rtol=0, atol=1e-12, msg=str(key))
        torch.testing.assert_close(g_points, ref_points, rtol=0, atol=1e-12, msg=str(key))


def _direct_collisions(grid: HashGrid, level: int, vertices) -> tuple[int, int]:
    """Distinct vertices and distinct slots by a plain Python dict of slot -> vertices."""
    n, t = grid.resolutions[level], grid.table_size
    slots: dict[int, set] = {}
    for v in vertices:
        if (n + 1) ** 3 <= t:
            slot = v[0] + (n + 1) * v[1] + (n + 1) ** 2 * v[2]
        else:
            slot = ((v[0] * PRIMES[0]) ^ (v[1] * PRIMES[1]) ^ (v[2] * PRIMES[2])) % 2**32 % t
        slots.setdefault(slot, set()).add(tuple(v))
    n_vertices = len({tuple(v) for v in vertices})
    return n_vertices, len(slots)


def test_collisions_over_all_vertices_match_direct_count():
    grid = HashGrid(4, 2, 6, 2, per_level_scale=2.0)  # T = 64: N = 2, 4, 8, 16
    counts = grid.count_collisions()
    for level, row in enumerate(counts):
        n = grid.resolutions[level]
        vertices = list(itertools.product(range(n + 1), repeat=3))
        n_vertices, n_slots = _direct_collisions(grid, level, vertices)
        assert row["vertices"] == n_vertices == (n + 1) ** 3
        assert row["used_slots"] == n_slots
        assert row["collisions"] == n_vertices - n_slots
    assert counts[0]["dense"] and counts[0]["collisions"] == 0
    assert counts[-1]["collisions"] == 17**3 - counts[-1]["used_slots"] > 0


def test_collisions_over_touched_vertices_match_direct_count():
    grid = HashGrid(3, 1, 8, 3, per_level_scale=3.0)  # N = 3, 9, 27; T = 256
    points = torch.rand(50, 3, generator=torch.Generator().manual_seed(6))
    counts = grid.count_collisions(points)
    for level, row in enumerate(counts):
        n = grid.resolutions[level]
        vertices = []
        for p in points.double().tolist():
            base = [min(math.floor(c * n), n - 1) for c in p]
            for corner in itertools.product((0, 1), repeat=3):
                vertices.append([b + c for b, c in zip(base, corner, strict=True)])
        n_vertices, n_slots = _direct_collisions(grid, level, vertices)
        assert (row["vertices"], row["used_slots"]) == (n_vertices, n_slots)


def test_measured_collisions_near_the_uniform_hash_expectation():
    grid = HashGrid(1, 1, 12, 40, per_level_scale=1.0)  # 41^3 = 68921 vertices into 4096 slots
    row = grid.count_collisions()[0]
    assert not row["dense"]
    expected = expected_collisions(41**3, 4096)
    assert abs(row["collisions"] - expected) < 0.01 * expected


def test_config_round_trip_and_init():
    grid = HashGrid.from_config({**SMALL, "log2_hashmap_size": 14})
    again = HashGrid.from_config(grid.config)
    assert again.config == grid.config and again.n_params() == grid.n_params()
    assert again.resolutions == grid.resolutions and again.offsets == grid.offsets
    assert grid.params.abs().max() <= 1e-4 and grid.params.std() > 1e-5
    finest = HashGrid.from_config({"otype": "HashGrid", "n_levels": 8, "n_features_per_level": 2,
                                   "log2_hashmap_size": 15, "base_resolution": 16,
                                   "finest_resolution": 512})
    assert finest.resolutions[-1] == 512


@pytest.mark.parametrize(
    "config, match",
    [
        ({**SMALL, "n_levels": 0}, "n_levels"),
        ({**SMALL, "log2_hashmap_size": 40}, "log2_hashmap_size"),
        ({**SMALL, "per_level_scale": 0.5}, "per_level_scale"),
        ({**SMALL, "finest_resolution": 64}, "exactly one"),
        ({**SMALL, "colour": 1}, "unknown field"),
        ({**SMALL, "otype": "Frequency"}, "otype"),
    ],
)
def test_bad_config_is_rejected(config, match):
    with pytest.raises(ValueError, match=match):
        HashGrid.from_config(config)


def test_bad_points_are_rejected():
    with pytest.raises(ValueError, match="points"):
        HashGrid.from_config(SMALL)(torch.zeros(4, 2))


def test_ngp_field_interface_box_and_gradients():
    from nerf_edu.fields import NGPField, VoxelField
    from nerf_edu.fields.ngp import trunc_exp

    box = [[-1.0, -2.0, -1.0], [1.0, 2.0, 3.0]]
    field = NGPField.from_config({"encoding": {**SMALL, "log2_hashmap_size": 10}, "aabb": box})
    assert NGPField.from_config(field.config).config == field.config
    points = torch.tensor([[0.0, 0.0, 1.0], [0.5, -1.9, 2.9], [1.1, 0.0, 0.0], [0.0, 0.0, -1.5]])
    dirs = torch.tensor([0.0, 0.0, 1.0]).expand(4, 3)
    sigma, rgb = field(points, dirs)
    assert sigma.shape == (4,) and rgb.shape == (4, 3)
    assert bool((sigma[:2] > 0).all()) and sigma[2:].tolist() == [0.0, 0.0]  # outside: 0
    torch.testing.assert_close(field.density(points), sigma)
    x_hat, inside = field.normalize(points[:2])
    torch.testing.assert_close(x_hat[0], torch.tensor([0.5, 0.5, 0.5]))
    (sigma.sum() + rgb.sum()).backward()
    assert field.encoding.params.grad.abs().sum() > 0
    voxel = VoxelField.from_config({"encoding": {"otype": "VoxelGrid", "resolution": 4,
                                                 "n_features": 2}, "aabb": box})
    assert voxel(points, dirs).rgb.shape == (4, 3)
    x = torch.tensor([0.0, 20.0], requires_grad=True)
    trunc_exp(x).sum().backward()
    torch.testing.assert_close(x.grad, torch.tensor([1.0, math.exp(15.0)]))
    with pytest.raises(ValueError, match="unknown field"):
        NGPField.from_config({"colour_mlp": {}})
