"""`nerf-edu export RUN --mesh FILE.ply`: marching cubes of a density field, mapped back to world
coordinates, measured by the Chamfer distance to the built-in scenes' exactly known surfaces;
the Chamfer distance itself against a brute-force reference; an end-to-end export of a small
trained ngp run; one-line errors."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial import cKDTree

from nerf_edu.cli import main
from nerf_edu.data.scenes import SCENES, Box, Sphere, sample_surface
from nerf_edu.train import TrainConfig, train
from nerf_edu.view.mesh import (
    MeshError,
    chamfer_distance,
    color_vertices,
    default_threshold,
    marching_cubes,
    mesh_points,
    run_density,
    sample_density,
    write_ply,
)
from tests.conftest import SMALL_HASH

BOX = [[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]]  # the built-in scenes' box


def sdf(shapes, p: torch.Tensor) -> torch.Tensor:
    """Exact signed distance (negative inside) to the union of spheres and boxes."""
    d = []
    for s in shapes:
        c = torch.tensor(s.center, dtype=p.dtype)
        if isinstance(s, Sphere):
            d.append((p - c).norm(dim=-1) - s.radius)
        else:
            q = (p - c).abs() - torch.tensor(s.half, dtype=p.dtype)
            d.append(q.clamp(min=0).norm(dim=-1) + q.max(dim=-1).values.clamp(max=0))
    return torch.stack(d).min(dim=0).values


def volume(shapes) -> float:
    """Volume of the union (the built-in scenes' shapes do not overlap)."""
    return sum(4 / 3 * math.pi * s.radius**3 if isinstance(s, Sphere) else 8 * np.prod(s.half)
               for s in shapes)


def area(shapes) -> float:
    return sum(4 * math.pi * s.radius**2 if isinstance(s, Sphere)
               else 8 * (s.half[0] * s.half[1] + s.half[1] * s.half[2] + s.half[0] * s.half[2])
               for s in shapes)


class SmoothShapes:
    """A field whose density is a smoothed indicator of a scene's shapes,
    σ = σ_max · sigmoid(−sdf / ε), and whose colour is a smooth function of position."""

    def __init__(self, shapes, sigma_max: float, eps: float) -> None:
        self.shapes, self.sigma_max, self.eps = shapes, sigma_max, eps

    def density(self, points):
        return self.sigma_max * torch.sigmoid(-sdf(self.shapes, points.double()) / self.eps)

    @staticmethod
    def color(points):
        return ((points + 1.5) / 3).clamp(0, 1)

    def __call__(self, points, dirs):
        return self.density(points), self.color(points)


# --------------------------------------------------------------------------------------------
# (a) marching cubes and the world mapping on an analytic field
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["sphere", "shapes"])
def test_marching_cubes_recovers_the_true_surface(name):
    """On σ = σ_max·sigmoid(−sdf/ε) the iso-level σ_max/2 is exactly the surface sdf = 0.
    Each vertex lies on a lattice edge (length h) that the surface crosses, so |sdf| ≤ h always;
    the linear interpolation along it is exact for a linear sdf and an odd sigmoid to second
    order, so its error is far smaller: the bounds below (mean 0.05 h, max 0.25 h at the box's
    cut edges and corners; measured 0.004–0.009 h and 0.008–0.15 h) fail for any mapping off by
    half a cell (mean |sdf| ≈ h/4). The Chamfer distance between 10^5 uniform points on the
    mesh and on the true surface is then the sampling term alone, the mean distance to the
    nearest of n uniform points on an area A, 0.5·sqrt(A/n) (Poisson points), plus a small
    geometric share (bound 0.05 h; measured below 0.01 h)."""
    shapes = SCENES[name].shapes
    res = 64
    h = 3.0 / (res - 1)
    field = SmoothShapes(shapes, 100.0, eps=h)
    grid = sample_density(field.density, BOX, res)
    assert grid.values.shape == (res, res, res) and np.allclose(grid.spacing, h)
    mesh = marching_cubes(grid, 50.0)
    err = sdf(shapes, torch.as_tensor(mesh.vertices)).abs().numpy()
    assert err.mean() < 0.05 * h and err.max() < 0.25 * h, (err.mean() / h, err.max() / h)
    n = 100_000
    truth = sample_surface(shapes, n, seed=0).points
    cd = chamfer_distance(mesh_points(mesh, n, seed=1), truth)
    sampling = 0.5 * math.sqrt(area(shapes) / n)
    assert cd < 1.05 * sampling + 0.05 * h, (cd, sampling, h)
    # faces wound outwards: a closed mesh of positive volume, the shapes' volume
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert abs(tm.volume - volume(shapes)) / volume(shapes) < 0.02, tm.volume
    # the vertex normals point out of the dense side
    outward = sdf(shapes, torch.as_tensor(mesh.vertices + 0.5 * h * mesh.normals))
    assert (outward > 0).float().mean() > 0.99


def test_vertex_colours_are_the_field_seen_from_outside():
    """A smooth colour field: each vertex gets the colour of its surface point (the short
    ray through it composites a few lattice cells about the surface, so within 4 h·|∇c|)."""
    shapes = SCENES["sphere"].shapes
    h = 3.0 / 47
    field = SmoothShapes(shapes, 200.0, eps=0.5 * h)
    grid = sample_density(field.density, BOX, 48)
    mesh = color_vertices(field, marching_cubes(grid, 100.0), spacing=h)
    expected = field.color(torch.as_tensor(mesh.vertices)).numpy()
    assert mesh.colors.shape == (len(mesh.vertices), 3) and mesh.colors.dtype == np.float32
    assert np.abs(mesh.colors - expected).max() < 4 * h / 3


def test_lattice_is_chunked_and_skips_empty_points():
    calls = []

    def density(p):
        calls.append(len(p))
        return (p.norm(dim=-1) < 0.5).float() * 10

    grid = sample_density(density, [[-1, -1, -1], [1, 1, 3]], 21, chunk=1000,
                          skip=lambda p: p[:, 2] > 1.0)
    assert grid.values.shape == (11, 11, 21)  # 21 along the longest side, cubic cells
    assert max(calls) <= 1000 and grid.evaluated == sum(calls) < grid.values.size
    assert np.allclose(grid.lo, -1) and np.allclose(grid.spacing, 0.2)
    assert grid.values[..., 11:].max() == 0  # z > 1: skipped, σ = 0


def test_the_occupancy_grid_bounds_and_skips_the_lattice():
    """A grid model's lattice covers the occupied cells only, each cell counted in the finest
    cascade that holds it (as the renderer looks it up), and skips the empty ones."""
    from types import SimpleNamespace

    from nerf_edu.render.occupancy import OccupancyGrid

    aabb = np.array([[-4.0] * 3, [4.0] * 3])  # aabb_scale 4: cascades of side 2, 4 and 8
    grid = OccupancyGrid.for_scene(torch.tensor(aabb, dtype=torch.float32), 4, resolution=8)
    assert grid.n_cascades == 3
    grid.occupied.zero_()
    grid.n_updates += 1

    def mark(cascade, point):
        lo, hi = grid.lo[cascade], grid.hi[cascade]
        ijk = ((torch.tensor(point) - lo) / (hi - lo) * 8).floor().long()
        grid.occupied[cascade, ijk[0] + 8 * (ijk[1] + 8 * ijk[2])] = True

    mark(0, (0.1, 0.1, 0.1))  # the cell [0, 0.25]^3 of the base cascade
    mark(2, (3.5, 0.5, 0.5))  # the cell [3, 4] x [0, 1]^2 of the outermost one
    mark(2, (-0.5, -0.5, -0.5))  # inside the base box: the renderer never looks there
    scene = SimpleNamespace(config=SimpleNamespace(model="ngp", occupancy=True), aabb=aabb,
                            fields={"field": SmoothShapes(SCENES["sphere"].shapes, 1.0, 0.1),
                                    "grid": grid}, data=SimpleNamespace(aabb_scale=4.0))
    rf = run_density(scene)
    assert np.allclose(rf.box, [[0, 0, 0], [4, 1, 1]]) and rf.base_side == 2.0
    assert default_threshold(rf.base_side) == 1.25
    inside = torch.tensor([[0.1, 0.1, 0.1], [3.5, 0.5, 0.5], [-0.5, -0.5, -0.5], [2, 0.5, 0.5]])
    assert rf.skip(inside).tolist() == [False, False, True, True]
    grid.occupied.zero_()
    with pytest.raises(MeshError, match="marks no cell occupied"):
        run_density(scene)


def test_sample_surface_is_uniform_by_area_and_on_the_surface():
    shapes = SCENES["shapes"].shapes
    s = sample_surface(shapes, 40_000, seed=3)
    assert np.abs(sdf(shapes, torch.as_tensor(s.points)).numpy()).max() < 1e-9
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1)
    outside = sdf(shapes, torch.as_tensor(s.points + 1e-3 * s.normals)).numpy()
    assert (outside > 0).all()  # normals point outwards
    assert s.colors.min() >= 0 and s.colors.max() <= 1
    # each shape's share of the points is its share of the area (the shapes do not overlap)
    share = np.array([area([sh]) for sh in shapes]) / area(shapes)
    near = np.stack([sdf([sh], torch.as_tensor(s.points)).abs().numpy() for sh in shapes])
    counts = np.bincount(near.argmin(0), minlength=len(shapes)) / len(s.points)
    assert np.abs(counts - share).max() < 0.01, (counts, share)
    # overlapping shapes: no point inside another shape (the union's surface only)
    pair = (Sphere((0.0, 0.0, 0.0), 0.5, (1, 0, 0)), Box((0.5, 0, 0), (0.3, 0.3, 0.3), (0, 1, 0)))
    p = sample_surface(pair, 5000).points
    assert (sdf(pair, torch.as_tensor(p)).abs().numpy() < 1e-9).all()


# --------------------------------------------------------------------------------------------
# (b) the Chamfer distance
# --------------------------------------------------------------------------------------------


def brute_chamfer(a, b) -> float:
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    return 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())


def test_chamfer_matches_brute_force():
    rng = np.random.default_rng(0)
    for n, m in ((1, 1), (5, 80), (200, 150)):
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(m, 3)) + 0.3
        assert chamfer_distance(a, b) == pytest.approx(brute_chamfer(a, b), rel=1e-12)
    with pytest.raises(ValueError, match="non-empty"):
        chamfer_distance(np.zeros((0, 3)), np.zeros((2, 3)))


points = arrays(np.float64, st.tuples(st.integers(1, 30), st.just(3)),
                elements=st.floats(-10, 10, allow_nan=False))


@given(points, points)
def test_chamfer_is_symmetric_and_matches_brute_force(a, b):
    assert chamfer_distance(a, b) == pytest.approx(chamfer_distance(b, a), abs=1e-12)
    assert chamfer_distance(a, b) == pytest.approx(brute_chamfer(a, b), rel=1e-9, abs=1e-12)
    assert chamfer_distance(a, b) >= 0


@given(points, st.randoms(use_true_random=False))
def test_chamfer_is_zero_on_identical_sets(a, rnd):
    order = list(range(len(a)))
    rnd.shuffle(order)
    assert chamfer_distance(a, a) == 0.0
    assert chamfer_distance(a, a[order]) == 0.0  # order does not matter


# --------------------------------------------------------------------------------------------
# (c) end to end: a small trained ngp run
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ngp_run(tmp_path_factory):
    """The built-in shapes, ngp, 200 steps of 512 rays at 24 px: about 7 s on one core."""
    run = tmp_path_factory.mktemp("mesh") / "run"
    cfg = TrainConfig(scene="shapes", scene_size=24, model="ngp", field=SMALL_HASH, steps=200,
                      eval_every=200, batch_rays=512, lr=1e-2, lr_final=1e-2, step_size=0.08,
                      grid_resolution=16, grid_every=8, eval_views=1, device="cpu")
    train(cfg, out=run, show_progress=False)
    return run


def test_export_writes_a_coloured_mesh_near_the_true_surface(ngp_run, tmp_path, capsys):
    """Measured: Chamfer distance 0.046 to the true surface (three spheres and a box in a box
    of side 3; lattice spacing 0.048); 32 % of the vertices lie within 0.03 of it (most others
    inside the shapes, where this short training leaves the density unconstrained), their
    colours 0.083 from the true ones there (mean absolute error; 0.134 for the mean colour),
    and each shape's vertices are, on average, of the colour of that shape."""
    shapes = SCENES["shapes"].shapes
    out, rec_file = tmp_path / "mesh.ply", tmp_path / "mesh.json"
    assert main(["export", str(ngp_run), "--mesh", str(out), "--resolution", "64",
                 "--device", "cpu", "--json", str(rec_file)]) == 0
    text = capsys.readouterr().out
    assert "vertices" in text and "Chamfer distance to the scene's true surface" in text
    rec = json.loads(rec_file.read_text())
    assert rec["threshold"] == pytest.approx(default_threshold(3.0))
    assert max(rec["lattice"]) == 64 and rec["evaluated"] <= np.prod(rec["lattice"])
    mesh = trimesh.load(out, process=False)
    assert len(mesh.vertices) == rec["vertices"] > 100 and len(mesh.faces) == rec["faces"]
    colors = mesh.visual.vertex_colors[:, :3] / 255.0
    assert colors.shape == (len(mesh.vertices), 3) and colors.std() > 0.05
    assert rec["chamfer"] < 0.1, rec["chamfer"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]
    # the colours: those of the true surface where the mesh lies on it
    truth = sample_surface(shapes, 100_000)
    dist, idx = cKDTree(truth.points).query(mesh.vertices)
    on = dist < 0.03
    assert on.mean() > 0.2
    error = np.abs(colors[on] - truth.colors[idx[on]]).mean()
    assert error < 0.75 * np.abs(truth.colors[idx[on]] - truth.colors.mean(0)).mean()
    label = np.stack([sdf([s], torch.as_tensor(truth.points)).abs().numpy()
                      for s in shapes]).argmin(0)[idx]
    mesh_mean = np.stack([colors[on & (label == k)].mean(0) for k in range(len(shapes))])
    true_mean = np.stack([truth.colors[idx[on & (label == k)]].mean(0)
                          for k in range(len(shapes))])
    nearest = np.linalg.norm(mesh_mean[:, None] - true_mean[None], axis=-1).argmin(1)
    assert nearest.tolist() == list(range(len(shapes))), (mesh_mean, true_mean)


@pytest.mark.parametrize("model, n_fine, field_name", [("nerf", 4, "fine"),
                                                       ("nerf", 0, "coarse"),
                                                       ("voxel", 0, "field")])
def test_every_model_exports(tmp_path, model, n_fine, field_name):
    """NeRF runs mesh their fine network (the coarse one without); voxel runs like ngp."""
    from nerf_edu.view.mesh import export_mesh
    from nerf_edu.view.scene import RunScene

    run = tmp_path / "run"
    field = {"encoding": {"otype": "VoxelGrid", "resolution": 12, "n_features": 2},
             "density_mlp": {"width": 16, "depth": 1}, "color_mlp": {"width": 16, "depth": 1}}
    cfg = TrainConfig(scene="sphere", scene_size=8, model=model, steps=3, eval_every=3,
                      batch_rays=64, n_coarse=8, n_fine=n_fine, width=16, depth=1,
                      field=field if model == "voxel" else None, step_size=0.2,
                      grid_resolution=8, eval_views=1, device="cpu")
    train(cfg, out=run, show_progress=False)
    rf = run_density(RunScene.open(run, device="cpu"))
    assert rf.field == field_name and rf.base_side == 3.0
    p = torch.rand(50, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(50, 3), dim=-1)
    sigma, rgb = rf.radiance(p, d)
    assert torch.allclose(rf.density(p), sigma) and rgb.shape == (50, 3)
    values = sample_density(rf.density, rf.box, 16, skip=rf.skip).values
    rec = export_mesh(run, tmp_path / "m.ply", resolution=16, show_progress=False,
                      threshold=float(np.median(values)), chamfer_points=1000)
    assert rec["field"] == field_name and rec["faces"] > 0 and "chamfer" in rec
    assert len(trimesh.load(tmp_path / "m.ply", process=False).faces) == rec["faces"]


# --------------------------------------------------------------------------------------------
# (d) errors: one line, nothing written
# --------------------------------------------------------------------------------------------


def test_empty_iso_surface_names_the_density_range(ngp_run, tmp_path, capsys):
    out = tmp_path / "m.ply"
    assert main(["export", str(ngp_run), "--mesh", str(out), "--resolution", "16",
                 "--threshold", "1e9", "--device", "cpu"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no surface at density 1e+09" in err
    assert "σ from" in err and "--threshold" in err
    assert not list(tmp_path.iterdir())
    grid = sample_density(lambda p: torch.zeros(len(p)), BOX, 8)
    with pytest.raises(MeshError, match="train the run longer"):
        marching_cubes(grid, 1.0)


@pytest.mark.parametrize("args, message", [
    (["--mesh", "{tmp}/m.obj"], "is not a .ply file"),
    (["--mesh", "{tmp}/exists.ply"], "exists and a mesh is never overwritten"),
    (["--mesh", "{tmp}/m.ply", "--resolution", "1"], "--resolution: must be a whole number"),
    (["--mesh", "{tmp}/m.ply", "--resolution", "5000"], "--resolution: must be a whole number"),
    (["--mesh", "{tmp}/m.ply", "--threshold", "-1"], "--threshold: must be a positive"),
    (["--mesh", "{tmp}/m.ply", "--threshold", "nan"], "--threshold: must be a positive"),
])
def test_bad_options_are_one_line_errors(tmp_path, capsys, args, message):
    (tmp_path / "exists.ply").write_text("keep me")
    args = [a.format(tmp=tmp_path) for a in args]
    assert main(["export", str(tmp_path / "no-run"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err, err
    assert (tmp_path / "exists.ply").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["exists.ply"]


def test_not_a_run_and_avatar_runs_are_refused(tmp_path, capsys):
    assert main(["export", str(tmp_path / "nothing"), "--mesh", str(tmp_path / "m.ply")]) == 2
    assert "not a run folder" in capsys.readouterr().err
    avatar = tmp_path / "avatar"
    avatar.mkdir()
    (avatar / "config.json").write_text(json.dumps({"model": "avatar", "threshold": 0.025}))
    assert main(["export", str(avatar), "--mesh", str(tmp_path / "m.ply")]) == 2
    assert "not supported for avatar runs" in capsys.readouterr().err
    assert not (tmp_path / "m.ply").exists()


def test_write_ply_leaves_no_partial_file(tmp_path, monkeypatch):
    grid = sample_density(lambda p: 10.0 * (p.norm(dim=-1) < 0.5), BOX, 16)
    mesh = marching_cubes(grid, 5.0)
    out = write_ply(tmp_path / "a.ply", mesh)
    assert len(trimesh.load(out, process=False).faces) == len(mesh.faces)

    def broken(self, data):
        self.write_text("half")
        raise OSError("disk full")

    monkeypatch.setattr(type(out), "write_bytes", broken)
    with pytest.raises(OSError, match="disk full"):
        write_ply(tmp_path / "b.ply", mesh)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.ply"]
