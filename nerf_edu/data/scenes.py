"""Built-in scenes: coloured shapes with analytic geometry, rendered by the package itself.

A scene is a few spheres and boxes with a texture (stripes or a checkerboard) and Lambertian
shading under one fixed light, so that its colour does not depend on the view. Each ground-truth
pixel is found by exact ray–shape intersection (2x2 supersampled, which gives the silhouettes a
fractional alpha), and the views are written as NeRF's synthetic scenes are: RGBA PNGs and
``transforms_{train,val,test}.json`` in the Blender form. The same loader then reads them, so
the built-in scene exercises exactly the code path of real data. Nothing is downloaded.

>>> sorted(SCENES)
['shapes', 'sphere']
>>> rgba = render_view(SCENES["sphere"].shapes, look_at((0.0, -4.0, 0.0)), 8, 8, 0.6911)
>>> rgba.shape, float(rgba[4, 4, 3]), float(rgba[0, 0, 3])
((8, 8, 4), 1.0, 0.0)
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = [
    "SCENES",
    "Box",
    "Scene",
    "Sphere",
    "camera_positions",
    "ensure_scene",
    "look_at",
    "render_view",
    "sample_surface",
    "scene_cache_dir",
    "write_scene",
]

#: Direction *towards* the light (world, z up) and the ambient share of the shading.
LIGHT = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])
AMBIENT = 0.35
#: NeRF's Blender scenes use this horizontal field of view and a camera radius of 4.
CAMERA_ANGLE_X = 0.6911112070083618
CAMERA_RADIUS = 4.0


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    color: tuple[float, float, float]
    pattern: str = "plain"  # plain | stripes | checker | noise
    frequency: float = 6.0


@dataclass(frozen=True)
class Box:
    center: tuple[float, float, float]
    half: tuple[float, float, float]
    color: tuple[float, float, float]
    pattern: str = "checker"
    frequency: float = 6.0


@dataclass(frozen=True)
class Scene:
    description: str
    shapes: tuple = field(default_factory=tuple)


SCENES: dict[str, Scene] = {
    "shapes": Scene(
        "three textured spheres and a checkered box inside [-1.5, 1.5]^3",
        (
            Sphere((0.55, 0.1, 0.0), 0.5, (0.85, 0.2, 0.15), "stripes", 5.0),
            Sphere((-0.6, 0.45, 0.1), 0.42, (0.2, 0.35, 0.9), "checker", 5.0),
            Sphere((0.0, -0.1, 0.75), 0.26, (0.95, 0.8, 0.15), "plain"),
            Box((-0.15, -0.65, -0.35), (0.38, 0.3, 0.3), (0.2, 0.75, 0.3), "checker", 4.0),
        ),
    ),
    "sphere": Scene(
        "one striped sphere of radius 0.8 at the origin",
        (Sphere((0.0, 0.0, 0.0), 0.8, (0.85, 0.35, 0.15), "stripes", 4.0),),
    ),
}


# --------------------------------------------------------------------------------------------
# Ray–shape intersection (float64 numpy; o, d: (R, 3), d unit length)
# --------------------------------------------------------------------------------------------


def _hit_sphere(o: np.ndarray, d: np.ndarray, s: Sphere):
    """Nearest t > 0 of |o + t d - c| = r (inf when missed) and the outward unit normal."""
    oc = o - np.asarray(s.center)
    b = np.einsum("ij,ij->i", oc, d)
    c = np.einsum("ij,ij->i", oc, oc) - s.radius**2
    disc = b * b - c
    sq = np.sqrt(np.maximum(disc, 0.0))
    t = np.where(-b - sq > 1e-9, -b - sq, -b + sq)
    t = np.where((disc >= 0) & (t > 1e-9), t, np.inf)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    return t, (p - np.asarray(s.center)) / s.radius


def _hit_box(o: np.ndarray, d: np.ndarray, b: Box):
    """Slab-method entry t of an axis-aligned box (inf when missed) and the face normal."""
    lo = np.asarray(b.center) - np.asarray(b.half)
    hi = np.asarray(b.center) + np.asarray(b.half)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1, t2 = (lo - o) * inv, (hi - o) * inv
    tmin, tmax = np.minimum(t1, t2), np.maximum(t1, t2)
    t_near, axis = tmin.max(axis=1), tmin.argmax(axis=1)
    t_far = tmax.min(axis=1)
    t = np.where((t_near <= t_far) & (t_near > 1e-9), t_near, np.inf)
    normal = np.zeros_like(o)
    normal[np.arange(len(o)), axis] = -np.sign(d[np.arange(len(o)), axis])
    return t, normal


#: The waves of the "noise" pattern: fixed random directions over four octaves (wave number
#: 1, 2, 4, 8 times the shape's frequency), amplitudes falling as 1/sqrt(octave), random phases.
_NOISE_RNG = np.random.default_rng(20240607)
_NOISE_WAVES = (_NOISE_RNG.normal(size=(32, 3))
                / np.linalg.norm(_NOISE_RNG.normal(size=(32, 3)), axis=1, keepdims=True)
                * (2.0 ** (np.arange(32) % 4))[:, None])
_NOISE_AMPLITUDES = 1.0 / np.sqrt(2.0 ** (np.arange(32) % 4))
_NOISE_PHASES = _NOISE_RNG.uniform(0, 2 * math.pi, 32)


def _noise(q: np.ndarray, k: float) -> np.ndarray:
    """A smooth, non-repeating brightness in [0.2, 1] at points q (R, 3): a sum of plane waves
    (a texture rich in blobs and corners at every scale, for feature detectors such as SIFT)."""
    v = np.sin(k * q @ _NOISE_WAVES.T + _NOISE_PHASES) @ _NOISE_AMPLITUDES
    v /= np.sqrt(0.5 * np.sum(_NOISE_AMPLITUDES**2))  # unit variance
    return 0.2 + 0.8 / (1.0 + np.exp(-2.0 * v))


def _texture(shape, p: np.ndarray) -> np.ndarray:
    """Albedo (R, 3) at surface points p: the shape's colour, darkened in a pattern (the
    "noise" pattern: continuously, see :func:`_noise`)."""
    color = np.asarray(shape.color)
    q = p - np.asarray(shape.center)
    k = shape.frequency
    if shape.pattern == "noise":
        return color * _noise(q, k)[:, None]
    if shape.pattern == "stripes":
        lat = np.arcsin(np.clip(q[:, 2] / np.linalg.norm(q, axis=1).clip(1e-12), -1, 1))
        dark = np.sin(k * 2 * lat) > 0
    elif shape.pattern == "checker":
        dark = (np.floor(k * q).sum(axis=1) % 2) == 1
    else:
        dark = np.zeros(len(p), dtype=bool)
    return np.where(dark[:, None], 0.45 * color, color)


def _shade(o: np.ndarray, d: np.ndarray, shapes) -> tuple[np.ndarray, np.ndarray]:
    """Colour (R, 3) and coverage (R,) of rays: nearest hit, Lambert + ambient."""
    best_t = np.full(len(o), np.inf)
    rgb = np.zeros_like(o)
    for shape in shapes:
        t, normal = (_hit_sphere if isinstance(shape, Sphere) else _hit_box)(o, d, shape)
        closer = t < best_t
        if not closer.any():
            continue
        p = o[closer] + t[closer, None] * d[closer]
        lambert = np.clip(normal[closer] @ LIGHT, 0.0, 1.0)
        rgb[closer] = _texture(shape, p) * (AMBIENT + (1 - AMBIENT) * lambert)[:, None]
        best_t[closer] = t[closer]
    return rgb, np.isfinite(best_t).astype(np.float64)


# --------------------------------------------------------------------------------------------
# The true surface (what a mesh of a trained field is measured against)
# --------------------------------------------------------------------------------------------


class SurfaceSamples(NamedTuple):
    """Points on a scene's surface with their outward unit normals and the colour the views
    show there (albedo under the scene's Lambertian light; it does not depend on the view)."""

    points: np.ndarray  #: (n, 3) float64
    normals: np.ndarray  #: (n, 3) float64
    colors: np.ndarray  #: (n, 3) float64 in [0, 1]


def _area(shape) -> float:
    if isinstance(shape, Sphere):
        return 4 * math.pi * shape.radius**2
    hx, hy, hz = shape.half
    return 8 * (hx * hy + hy * hz + hx * hz)


def _on_shape(shape, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n uniform points on one shape's boundary and their outward normals."""
    c = np.asarray(shape.center, dtype=np.float64)
    if isinstance(shape, Sphere):
        normal = rng.standard_normal((n, 3))
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        return c + shape.radius * normal, normal
    half = np.asarray(shape.half, dtype=np.float64)
    face_area = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])
    axis = rng.choice(3, size=n, p=face_area / face_area.sum())  # each axis: two faces
    sign = rng.choice((-1.0, 1.0), size=n)
    q = rng.uniform(-1.0, 1.0, (n, 3))
    q[np.arange(n), axis] = sign
    normal = np.zeros((n, 3))
    normal[np.arange(n), axis] = sign
    return c + q * half, normal


def _inside(shape, p: np.ndarray) -> np.ndarray:
    """Points strictly inside a shape (its boundary excluded)."""
    q = p - np.asarray(shape.center, dtype=np.float64)
    if isinstance(shape, Sphere):
        return np.einsum("ij,ij->i", q, q) < shape.radius**2 * (1 - 1e-9)
    return (np.abs(q) < np.asarray(shape.half) * (1 - 1e-9)).all(axis=1)


def sample_surface(shapes, n: int, seed: int = 0) -> SurfaceSamples:
    """``n`` points spread uniformly by area over the surface of the union of ``shapes`` (a
    scene's spheres and boxes): each shape's boundary is sampled in proportion to its area and
    points inside another shape (hidden, not surface) are dropped and drawn again.

    >>> s = sample_surface(SCENES["sphere"].shapes, 1000)
    >>> bool(np.allclose(np.linalg.norm(s.points, axis=1), 0.8)), s.colors.shape
    (True, (1000, 3))
    """
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"sample_surface: n must be a positive integer, got {n!r}")
    shapes = tuple(shapes)
    if not shapes:
        raise ValueError("sample_surface: no shapes")
    rng = np.random.default_rng(seed)
    areas = np.array([_area(s) for s in shapes])
    points, normals, colors, have = [], [], [], 0
    while have < n:
        before = have
        counts = rng.multinomial(max(n - have, 64), areas / areas.sum())
        for i, (shape, m) in enumerate(zip(shapes, counts, strict=True)):
            if not m:
                continue
            p, normal = _on_shape(shape, int(m), rng)
            hidden = np.zeros(len(p), dtype=bool)
            for j, other in enumerate(shapes):
                if j != i:
                    hidden |= _inside(other, p)
            p, normal = p[~hidden], normal[~hidden]
            lambert = np.clip(normal @ LIGHT, 0.0, 1.0)
            points.append(p)
            normals.append(normal)
            colors.append(_texture(shape, p) * (AMBIENT + (1 - AMBIENT) * lambert)[:, None])
            have += len(p)
        if have == before:  # a round of draws all hidden: the shapes have no outer surface
            raise ValueError("sample_surface: every point drawn lies inside another shape")
    pick = rng.permutation(have)[:n]
    return SurfaceSamples(*(np.concatenate(x)[pick] for x in (points, normals, colors)))


# --------------------------------------------------------------------------------------------
# Cameras and views
# --------------------------------------------------------------------------------------------


def look_at(position, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """The 4x4 camera-to-world matrix (OpenGL: camera looks down −z, +y up) of a camera at
    ``position`` looking at ``target``.

    >>> look_at((0.0, -4.0, 0.0))[:3, 2].tolist()  # +z of the camera points back at it
    [0.0, -1.0, 0.0]
    """
    pos = np.asarray(position, dtype=np.float64)
    z = pos - np.asarray(target, dtype=np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, dtype=np.float64), z)
    if np.linalg.norm(x) < 1e-9:  # looking straight along `up`
        x = np.cross((0.0, 1.0, 0.0), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, pos
    return m


def camera_positions(split: str, n: int, radius: float = CAMERA_RADIUS) -> np.ndarray:
    """(n, 3) camera centres: training views on a golden-angle spiral over the sphere above
    −15° elevation, validation views at seeded random places there, test views on a circle at
    30° elevation (novel views between the training ones)."""
    if split == "train":
        z = np.linspace(-0.25, 0.95, n)
        phi = np.arange(n) * math.pi * (3 - math.sqrt(5))
    elif split == "val":
        rng = np.random.default_rng(1234)
        z, phi = rng.uniform(-0.25, 0.95, n), rng.uniform(0, 2 * math.pi, n)
    elif split == "test":
        z = np.full(n, math.sin(math.radians(30)))
        phi = np.linspace(0, 2 * math.pi, n, endpoint=False) + 0.3
    else:
        raise ValueError(f"split: expected train, val or test, got {split!r}")
    rho = np.sqrt(1 - z * z)
    return radius * np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


def render_view(
    shapes, c2w: np.ndarray, w: int, h: int, camera_angle_x: float, supersample: int = 2
) -> np.ndarray:
    """Ground-truth RGBA (h, w, 4) float32 of ``shapes`` seen by a pinhole camera, with
    ``supersample``² rays per pixel averaged (premultiplied colour divided by coverage)."""
    s = supersample
    focal = 0.5 * w / math.tan(0.5 * camera_angle_x)
    offsets = (np.arange(s) + 0.5) / s
    u = (np.arange(w)[:, None] + offsets[None, :]).reshape(-1)
    v = (np.arange(h)[:, None] + offsets[None, :]).reshape(-1)
    vv, uu = np.meshgrid(v, u, indexing="ij")
    dirs_cam = np.stack(
        [(uu - 0.5 * w) / focal, -(vv - 0.5 * h) / focal, -np.ones_like(uu)], axis=-1
    ).reshape(-1, 3)
    d = dirs_cam @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(c2w[:3, 3], d.shape)
    rgb, cover = _shade(np.ascontiguousarray(o), d, shapes)
    rgb = (rgb * cover[:, None]).reshape(h, s, w, s, 3).mean(axis=(1, 3))
    alpha = cover.reshape(h, s, w, s).mean(axis=(1, 3))
    rgb = np.where(alpha[..., None] > 0, rgb / np.maximum(alpha[..., None], 1e-12), 0.0)
    return np.concatenate([rgb, alpha[..., None]], axis=-1).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Writing and caching
# --------------------------------------------------------------------------------------------


def write_scene(
    name: str,
    out: str | Path,
    *,
    size: int = 64,
    n_train: int = 48,
    n_val: int = 8,
    n_test: int = 8,
) -> Path:
    """Render scene ``name`` and write it to ``out`` in the Blender transforms.json form:
    ``transforms_{train,val,test}.json`` and RGBA PNGs under ``train/``, ``val/``, ``test/``.
    Returns ``out``."""
    from PIL import Image

    if name not in SCENES:
        raise ValueError(f"scene: unknown name '{name}'; available: {', '.join(sorted(SCENES))}")
    for arg, value in (("size", size), ("n_train", n_train), ("n_val", n_val), ("n_test", n_test)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{arg}: must be a positive integer, got {value!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shapes = SCENES[name].shapes
    for split, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        (out / split).mkdir(exist_ok=True)
        frames = []
        for i, pos in enumerate(camera_positions(split, n)):
            c2w = look_at(pos)
            rgba = render_view(shapes, c2w, size, size, CAMERA_ANGLE_X)
            png = np.clip(np.round(rgba * 255), 0, 255).astype(np.uint8)
            Image.fromarray(png, "RGBA").save(out / split / f"r_{i}.png")
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w.tolist()})
        doc = {"camera_angle_x": CAMERA_ANGLE_X, "frames": frames}
        (out / f"transforms_{split}.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "scene.json").write_text(
        json.dumps(
            {"name": name, "size": size, "description": SCENES[name].description,
             "shapes": [asdict(s) | {"kind": type(s).__name__} for s in shapes]},
            indent=2,
        ) + "\n"
    )
    return out


def scene_cache_dir() -> Path:
    """Where built-in scenes are cached: ``$NERF_EDU_CACHE``, else ``$XDG_CACHE_HOME/nerf-edu``,
    else ``~/.cache/nerf-edu``."""
    if os.environ.get("NERF_EDU_CACHE"):
        return Path(os.environ["NERF_EDU_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "nerf-edu"


def ensure_scene(name: str, size: int = 64, **counts: int) -> Path:
    """The folder of built-in scene ``name`` at ``size`` px, rendered on first use and cached
    (written to a temporary folder, then renamed, so a half-written scene is never used)."""
    if name not in SCENES:
        raise ValueError(f"scene: unknown name '{name}'; available: {', '.join(sorted(SCENES))}")
    key = {"scene": repr(SCENES[name]), "size": size, **counts, "v": 1}
    return cached_folder(f"{name}-{size}px", key, lambda tmp: write_scene(name, tmp, size=size,
                                                                            **counts))


def cached_folder(stem: str, key: dict, build: Callable[[Path], object]) -> Path:
    """``scene_cache_dir()/scenes/STEM-HASH`` with HASH from ``key``; on first use ``build(tmp)``
    writes it into a temporary folder that is then renamed, so a half-written folder (a crash,
    a concurrent run) is never used. A finished folder holds ``scene.json``."""
    text = json.dumps(key, sort_keys=True)
    digest = hashlib.sha1(text.encode()).hexdigest()[:10]
    target = scene_cache_dir() / "scenes" / f"{stem}-{digest}"
    if (target / "scene.json").is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{stem.split('-')[0]}-", dir=target.parent))
    try:
        build(tmp)
        try:
            os.replace(tmp, target)
        except OSError:  # another process won the race; use its copy
            if not (target / "scene.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target
