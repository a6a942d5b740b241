r"""A mesh of a trained run's density: ``nerf-edu export RUN --mesh FILE.ply``.

A radiance field has no surface, only a density :math:`\sigma(\mathbf x)`; a mesh is one of
its iso-surfaces :math:`\{\mathbf x : \sigma(\mathbf x) = \sigma^*\}`, as instant-ngp's
"marching cubes" export and nerfstudio's ``ns-export`` take it:

1. **Sample** :math:`\sigma` on a regular lattice over the scene box: ``resolution`` points
   along the box's longest side (instant-ngp's default is 128) and near-cubic cells on the
   others, in chunks (memory stays bounded). A NeRF run's density is its fine network's (the
   coarse one's without). For ``ngp`` / ``voxel`` runs the occupancy grid (Chapter 6) shrinks
   the box to its occupied cells and those cells alone are evaluated: the rest is σ = 0, as
   for the renderer, which skips them too.
2. **Marching cubes** (Lorensen & Cline, scikit-image's Lewiner variant) at :math:`\sigma^*`:
   vertices interpolated linearly along the lattice edges the iso-level crosses, mapped back
   to world coordinates :math:`\mathbf x = \mathbf{lo} + (i, j, k) \odot \mathbf h`; faces
   wound so that their normals point out of the dense side.
3. **Colour** each vertex with what a camera looking at the surface from outside sees there:
   a short ray along the inward normal :math:`-\hat{\mathbf n}` through the vertex, volume
   rendered (:math:`\hat{\mathbf n} = -\nabla\sigma / \lVert\nabla\sigma\rVert`, from the
   lattice; :func:`color_vertices`).
4. **Write** a binary PLY with per-vertex RGB (trimesh), into a temporary file that is renamed
   when complete.

**The default threshold** is instant-ngp's: :math:`\sigma^* = 2.5` per unit of its unit
cube (``compute_and_save_marching_cubes_mesh(..., thresh = 2.5f)`` in its testbed), carried to
world units, :math:`\sigma^* = 2.5 / L` with :math:`L` the side of the *base box* (the scene
box shrunk ``aabb_scale`` times: exactly the cube instant-ngp normalises a scene to, 3 units
on the built-in scenes, so :math:`\sigma^* = 0.83`). Density is an inverse length, so a
threshold fixed in world units would mean one surface in a Blender scene and another in the
fox's file coordinates; per unit of the scene's own box it means the same in both. It is a
low level — one renderer step (box diagonal / 256) of it has optical thickness 0.017, just
above what the occupancy grid calls empty (0.01) — and it should be: a trained density is
near zero outside and rises over a fine grid cell at a surface, often with higher,
unconstrained values inside, so the outermost level that is not empty space traces the
surface best. Measured on two ngp runs of 400 steps at 32 px with the default step (the
built-in sphere and shapes; lattice 96): the Chamfer distance to the true surface is 0.026
and 0.037 at this default, against 0.025 and 0.023 at the best level of a sweep over
σ = 0.25 … 10 (σ = 1.5 and 4), and 0.16 and 0.15 at the level where one renderer step is
half opaque, :math:`\ln 2 / \Delta t = 34`. ``--threshold`` sets another level.

**Measuring a mesh.** On the built-in scenes the true surface is known exactly (spheres and
boxes, :func:`nerf_edu.data.scenes.sample_surface`), so :func:`chamfer_distance` between
points spread uniformly over the mesh and over the true surface — the mean of the two mean
nearest-neighbour distances, in world units — scores the geometry.

>>> import torch
>>> ball = lambda p: 100.0 * (p.norm(dim=-1) < 0.5).float()   # σ = 100 inside r = 0.5
>>> grid = sample_density(ball, [[-1, -1, -1], [1, 1, 1]], 33)
>>> mesh = marching_cubes(grid, 50.0)
>>> r = np.linalg.norm(mesh.vertices, axis=1)
>>> bool(abs(r.mean() - 0.5) < grid.spacing.max())
True
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

__all__ = ["DensityGrid", "Mesh", "MeshError", "chamfer_distance", "color_vertices",
           "default_threshold", "export_mesh", "marching_cubes", "mesh_points",
           "run_density", "sample_density", "scene_shapes", "write_ply"]

#: Lattice points along the longest side of the box (instant-ngp's default is 128).
DEFAULT_RESOLUTION = 128
#: The largest resolution accepted (1024³ float32 densities are 4 GiB).
MAX_RESOLUTION = 1024
#: Points spread over the mesh and over the true surface for the Chamfer distance.
CHAMFER_POINTS = 100_000

DensityFn = Callable[[torch.Tensor], torch.Tensor]
#: (points (M, 3), unit directions (M, 3)) -> (sigma (M,), rgb (M, 3))
FieldFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


class MeshError(ValueError):
    """A mesh that cannot be made as asked (e.g. no iso-surface at the threshold); the message
    says why and what to change."""


class DensityGrid(NamedTuple):
    """σ on a lattice: ``values[i, j, k]`` at ``lo + (i, j, k) * spacing`` (world units)."""

    values: np.ndarray  #: (nx, ny, nz) float32
    lo: np.ndarray  #: (3,) float64
    spacing: np.ndarray  #: (3,) float64 lattice step per axis
    evaluated: int  #: field evaluations (lattice points not skipped as empty)


class Mesh(NamedTuple):
    """A triangle mesh in world coordinates, faces wound counter-clockwise seen from outside."""

    vertices: np.ndarray  #: (V, 3) float64
    faces: np.ndarray  #: (F, 3) int64
    normals: np.ndarray  #: (V, 3) float64 outward unit normals (out of the dense side)
    colors: np.ndarray | None = None  #: (V, 3) float32 RGB in [0, 1]


# --------------------------------------------------------------------------------------------
# 1. Sample the density on a lattice
# --------------------------------------------------------------------------------------------


def lattice_shape(box, resolution: int) -> tuple[tuple[int, int, int], np.ndarray, np.ndarray]:
    """``(shape, lo, spacing)`` of a lattice over ``box`` ((2, 3) [min, max]): ``resolution``
    points along its longest side, the others in proportion (at least 2), each axis spanning
    the box exactly."""
    box = np.asarray(box, dtype=np.float64)
    extent = box[1] - box[0]
    if box.shape != (2, 3) or not (extent > 0).all():
        raise ValueError(f"box: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > "
                         f"min, got {box.tolist()}")
    if isinstance(resolution, bool) or not isinstance(resolution, int) or \
            not 2 <= resolution <= MAX_RESOLUTION:
        raise ValueError(f"resolution: must be a whole number in 2..{MAX_RESOLUTION}, got "
                         f"{resolution!r}")
    n = np.maximum(2, np.round((resolution - 1) * extent / extent.max()).astype(int) + 1)
    return tuple(int(v) for v in n), box[0], extent / (n - 1)


@torch.no_grad()
def sample_density(density_fn: DensityFn, box, resolution: int, *,
                   skip: Callable[[torch.Tensor], torch.Tensor] | None = None,
                   device: torch.device | str = "cpu", chunk: int = 2**18,
                   show_progress: bool = False) -> DensityGrid:
    """σ = ``density_fn(points (M, 3))`` on the lattice of :func:`lattice_shape`, ``chunk``
    points at a time (float32 on ``device``). ``skip(points)`` (optional) marks points known to
    be empty (σ = 0 there, not evaluated)."""
    from nerf_edu.instrument import progress

    shape, lo, spacing = lattice_shape(box, resolution)
    nx, ny, nz = shape
    total = nx * ny * nz
    values = np.zeros(total, dtype=np.float32)
    lo_t = torch.tensor(lo, dtype=torch.float64, device=device)
    h_t = torch.tensor(spacing, dtype=torch.float64, device=device)
    evaluated = 0
    for start in progress(range(0, total, chunk), desc="density", unit="chunk",
                          disable=not show_progress):
        idx = torch.arange(start, min(total, start + chunk), device=device)
        ijk = torch.stack([idx // (ny * nz), (idx // nz) % ny, idx % nz], dim=-1)
        points = (lo_t + ijk.to(torch.float64) * h_t).to(torch.float32)
        sigma = torch.zeros(len(idx), dtype=torch.float32, device=device)
        keep = torch.ones(len(idx), dtype=torch.bool, device=device) if skip is None \
            else ~skip(points)
        if bool(keep.any()):
            sigma[keep] = density_fn(points[keep]).reshape(-1).float()
            evaluated += int(keep.sum())
        values[start:start + len(idx)] = torch.nan_to_num(sigma, nan=0.0).cpu().numpy()
    return DensityGrid(values.reshape(shape), lo, spacing, evaluated)


# --------------------------------------------------------------------------------------------
# 2. Marching cubes
# --------------------------------------------------------------------------------------------


def _suggest(values: np.ndarray) -> str:
    """A threshold inside the range of the densities found (for error messages)."""
    hi = float(values.max())
    return f"{hi / 2:.3g}" if hi > 0 else "none: the field is empty"


def marching_cubes(grid: DensityGrid, threshold: float) -> Mesh:
    """The iso-surface σ = ``threshold`` of ``grid`` in world coordinates (see the module
    docstring); a :class:`MeshError` naming the range of densities found when there is none."""
    from skimage import measure

    if not (math.isfinite(threshold) and threshold > 0):
        raise MeshError(f"threshold: must be a positive density, got {threshold}")
    values = grid.values
    lo, hi = float(values.min()), float(values.max())
    if not lo < threshold < hi:
        where = "above" if threshold >= hi else "below"
        hint = ("train the run longer (σ is 0 everywhere)" if hi <= 0 else
                f"pass --threshold between them, e.g. {_suggest(values)}")
        raise MeshError(f"no surface at density {threshold:.4g}: it is {where} every density "
                        f"found on the lattice (σ from {lo:.4g} to {hi:.4g}); {hint}")
    verts, faces, normals, _ = measure.marching_cubes(values, level=threshold,
                                                      spacing=tuple(grid.spacing),
                                                      allow_degenerate=False)
    # scikit-image's normals follow the descending gradient (out of the dense side); its faces
    # are wound the other way: flip them so that right-handed face normals point outwards
    norms = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(norms > 0, normals / np.maximum(norms, 1e-12), 0.0)
    return Mesh(verts.astype(np.float64) + grid.lo, faces[:, ::-1].astype(np.int64).copy(),
                normals.astype(np.float64))


# --------------------------------------------------------------------------------------------
# 3. Vertex colours
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def color_vertices(field_fn: FieldFn, mesh: Mesh, *, spacing: float, outside: float = 2.0,
                   inside: float = 4.0, samples: int = 24, device: torch.device | str = "cpu",
                   chunk: int = 2**18) -> Mesh:
    r"""``mesh`` with ``colors``: at each vertex :math:`\mathbf v` with outward normal
    :math:`\hat{\mathbf n}`, the colour of a short ray along :math:`-\hat{\mathbf n}` from
    ``outside`` lattice cells (of ``spacing``) outside the vertex to ``inside`` cells inside it,
    ``samples`` samples composited with the volume-rendering weights
    :math:`w_i = T_i (1 - e^{-\sigma_i \delta})` and normalised by their sum: what a camera
    looking at the surface from outside sees there. (The radiance *at* the vertex, where
    σ is only the threshold, is less well trained: on the built-in scenes the composited
    colour is about half as far from the true one.) ``field_fn(points, dirs)`` gives
    ``(sigma, rgb)``; a ray that stays transparent takes the colour at its vertex."""
    normals = np.where(np.linalg.norm(mesh.normals, axis=1, keepdims=True) > 0.5, mesh.normals,
                       [0.0, 0.0, 1.0])  # a vertex without a normal is viewed from above
    t = torch.linspace(-outside * spacing, inside * spacing, samples, device=device)
    delta = float(t[1] - t[0]) if samples > 1 else spacing
    out = np.zeros((len(mesh.vertices), 3), dtype=np.float32)
    step = max(1, chunk // samples)
    for s in range(0, len(out), step):
        v = torch.as_tensor(mesh.vertices[s:s + step], dtype=torch.float32, device=device)
        n = torch.as_tensor(normals[s:s + step], dtype=torch.float32, device=device)
        points = v[:, None] - n[:, None] * t[None, :, None]  # (m, samples, 3), outside first
        dirs = (-n)[:, None].expand_as(points)
        sigma, rgb = field_fn(points.reshape(-1, 3), dirs.reshape(-1, 3))
        sigma = torch.nan_to_num(sigma.reshape(points.shape[:2]).float(), nan=0.0).clamp(min=0)
        rgb = rgb.reshape(points.shape).float()
        alpha = 1 - torch.exp(-sigma * delta)
        trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]],
                                        dim=1), dim=1)
        w = trans * alpha
        opacity = w.sum(dim=1, keepdim=True)
        at_vertex = field_fn(v, -n)[1].float()
        color = torch.where(opacity > 1e-6, (w[..., None] * rgb).sum(1) / opacity.clamp(
            min=1e-6), at_vertex)
        out[s:s + step] = color.clamp(0, 1).cpu().numpy()
    return mesh._replace(colors=out)


# --------------------------------------------------------------------------------------------
# 4. Writing
# --------------------------------------------------------------------------------------------


def write_ply(path: str | Path, mesh: Mesh) -> Path:
    """``mesh`` as a binary PLY (vertex colours as 8-bit RGBA when it has them), written to a
    temporary file beside ``path`` and renamed, so ``path`` is never half written."""
    import trimesh

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    colors = None
    if mesh.colors is not None:
        rgb = np.clip(np.round(mesh.colors * 255), 0, 255).astype(np.uint8)
        colors = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_normals=mesh.normals,
                         vertex_colors=colors, process=False)
    data = tm.export(file_type="ply", encoding="binary")
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


# --------------------------------------------------------------------------------------------
# Measuring: Chamfer distance to the true surface
# --------------------------------------------------------------------------------------------


def chamfer_distance(points_a, points_b) -> float:
    r"""Symmetric Chamfer distance of two point sets (world units, not squared):

    .. math::
        d(A, B) = \tfrac12\Bigl(\tfrac1{|A|}\sum_{a\in A}\min_{b\in B}\lVert a-b\rVert
                  + \tfrac1{|B|}\sum_{b\in B}\min_{a\in A}\lVert a-b\rVert\Bigr)

    (nearest neighbours from scipy's k-d tree).

    >>> chamfer_distance([[0.0, 0, 0], [1, 0, 0]], [[0.0, 0, 0]])
    0.25
    """
    from scipy.spatial import cKDTree

    a = np.asarray(points_a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(points_b, dtype=np.float64).reshape(-1, 3)
    if not len(a) or not len(b):
        raise ValueError("chamfer_distance: both point sets must be non-empty")
    d_ab = cKDTree(b).query(a, k=1)[0]
    d_ba = cKDTree(a).query(b, k=1)[0]
    return float(0.5 * (d_ab.mean() + d_ba.mean()))


def mesh_points(mesh: Mesh, n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) points spread uniformly by area over ``mesh``'s triangles."""
    rng = np.random.default_rng(seed)
    tri = mesh.vertices[mesh.faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise ValueError("mesh_points: the mesh has no area")
    face = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    t = tri[face]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def scene_shapes(data) -> tuple | None:
    """The spheres and boxes of a dataset written by :func:`nerf_edu.data.write_scene` (its
    ``scene.json``), or None for any other dataset (no known true surface)."""
    from nerf_edu.data.scenes import Box, Sphere

    try:
        doc = json.loads((Path(data.root) / "scene.json").read_text())
        shapes = []
        for s in doc["shapes"]:
            s = dict(s)
            kind = s.pop("kind")
            cls = {"Sphere": Sphere, "Box": Box}[kind]
            shapes.append(cls(**{k: tuple(v) if isinstance(v, list) else v
                                 for k, v in s.items()}))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return tuple(shapes) or None


# --------------------------------------------------------------------------------------------
# A run's field: density, colour, box, threshold
# --------------------------------------------------------------------------------------------


class RunField(NamedTuple):
    """What meshing needs of a run (:func:`run_density`)."""

    density: DensityFn
    radiance: FieldFn  #: (sigma, rgb) at points seen along directions
    box: np.ndarray  #: (2, 3) where to sample
    skip: Callable[[torch.Tensor], torch.Tensor] | None  #: empty points (occupancy grid)
    base_side: float  #: the side of the base box (for the default threshold)
    field: str  #: which field: "fine", "coarse" or "field"


#: instant-ngp's marching-cubes density threshold, per unit of its unit cube.
NGP_THRESHOLD = 2.5


def default_threshold(base_side: float) -> float:
    r""":math:`\sigma^* = 2.5 / L`: instant-ngp's threshold in world units, :math:`L` the side
    of the base box (see the module docstring).

    >>> round(default_threshold(3.0), 4)   # the built-in scenes' box [-1.5, 1.5]^3
    0.8333
    """
    if not (math.isfinite(base_side) and base_side > 0):
        raise ValueError(f"default_threshold: base_side must be > 0, got {base_side}")
    return NGP_THRESHOLD / base_side


def _occupied_box(grid, aabb: np.ndarray) -> np.ndarray | None:
    """The box of the occupancy grid's occupied cells (each cell counted in the finest cascade
    that holds it, as the renderer looks it up), clipped to ``aabb``; None when none is."""
    boxes = []
    r = grid.resolution
    for k in range(grid.n_cascades):
        cells = torch.nonzero(grid.occupied[k]).squeeze(-1)
        if not cells.numel():
            continue
        size = (grid.hi[k] - grid.lo[k]) / r
        corner = grid.lo[k] + grid.cell_coords(cells).to(size.dtype) * size
        cascade, _, _ = grid.locate(corner + 0.5 * size)
        corner = corner[cascade == k]
        if corner.numel():
            boxes.append(torch.stack([corner.min(0).values, (corner + size).max(0).values]))
    if not boxes:
        return None
    b = torch.stack(boxes).cpu().numpy().astype(np.float64)
    box = np.stack([b[:, 0].min(0), b[:, 1].max(0)])
    return np.stack([np.maximum(box[0], aabb[0]), np.minimum(box[1], aabb[1])])


def run_density(scene) -> RunField:
    """The density and radiance of a :class:`~nerf_edu.view.scene.RunScene`'s field, where to
    sample it and the side of its base box (for the default threshold)."""
    config, fields = scene.config, scene.fields
    aabb = scene.aabb
    base_side = float((aabb[1] - aabb[0]).max()) / float(scene.data.aabb_scale)
    if config.model == "nerf":
        name = "fine" if fields.get("fine") is not None else "coarse"
        field = fields[name]
        needs_dirs = field.dir_encoding is not None

        def density(p):
            d = torch.zeros_like(p)
            d[:, 2] = -1.0
            return field(p, d if needs_dirs else None).sigma

        def radiance(p, d):
            return tuple(field(p, d if needs_dirs else None))

        return RunField(density, radiance, aabb, None, base_side, name)
    field, grid = fields["field"], fields["grid"]
    box, skip = aabb, None
    if config.occupancy and int(grid.n_updates) > 0:
        occupied = _occupied_box(grid, aabb)
        if occupied is None:
            raise MeshError("the run's occupancy grid marks no cell occupied: the field is "
                            "empty; train the run longer")
        box = occupied

        def skip(p):
            return ~grid.is_occupied(p)

    return RunField(field.density, lambda p, d: tuple(field(p, d)), box, skip, base_side,
                    "field")


def export_mesh(run_dir: str | Path, out: str | Path, *, resolution: int = DEFAULT_RESOLUTION,
                threshold: float | None = None, device: str = "auto",
                show_progress: bool = True, chamfer_points: int = CHAMFER_POINTS) -> dict:
    """Mesh the newest checkpoint of the NeRF / ngp / voxel run ``run_dir`` (see the module
    docstring) and write it to the PLY ``out``. Returns a record: ``path``, ``vertices``,
    ``faces``, ``threshold`` (and ``threshold_rule``), ``lattice`` (points per axis),
    ``spacing``, ``box``, ``evaluated`` (field evaluations), ``density_range``, ``seconds``
    (sampling to writing; loading and the Chamfer distance excluded) and, when the run's
    scene is a built-in one, ``chamfer`` — the Chamfer distance to its true surface
    (``chamfer_points`` points on each) — with ``scene_extent`` (the longest side of the scene
    box) to read it against."""
    from nerf_edu.data.scenes import sample_surface
    from nerf_edu.view.scene import RunScene

    scene = RunScene.open(run_dir, device=device)
    start = time.perf_counter()
    rf = run_density(scene)
    if threshold is None:
        threshold = default_threshold(rf.base_side)
        rule = f"instant-ngp's 2.5 / base box side {rf.base_side:.4g}"
    else:
        rule = "given"
    grid = sample_density(rf.density, rf.box, resolution, skip=rf.skip, device=scene.device,
                          show_progress=show_progress)
    mesh = marching_cubes(grid, float(threshold))
    if not len(mesh.faces):
        raise MeshError(f"the surface at density {threshold:.4g} has no triangle; pass a "
                        f"lower --threshold, e.g. {_suggest(grid.values)}")
    mesh = color_vertices(rf.radiance, mesh, spacing=float(grid.spacing.max()),
                          device=scene.device)
    write_ply(out, mesh)
    seconds = time.perf_counter() - start
    rec = {"path": str(out), "run": str(run_dir), "model": scene.config.model,
           "field": rf.field, "vertices": int(len(mesh.vertices)),
           "faces": int(len(mesh.faces)), "threshold": float(threshold),
           "threshold_rule": rule, "lattice": list(grid.values.shape),
           "spacing": float(grid.spacing.max()), "box": np.asarray(rf.box).tolist(),
           "evaluated": grid.evaluated,
           "density_range": [float(grid.values.min()), float(grid.values.max())],
           "seconds": seconds}
    shapes = scene_shapes(scene.data)
    if shapes is not None:
        truth = sample_surface(shapes, chamfer_points, seed=0).points
        rec["chamfer"] = chamfer_distance(mesh_points(mesh, chamfer_points, seed=1), truth)
        rec["scene_extent"] = float((scene.aabb[1] - scene.aabb[0]).max())
    return rec
