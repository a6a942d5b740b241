"""A capture whose camera poses are known: the package renders a textured table-top scene from
cameras on two rings around it, as a reader would walk around an object with a phone. The poses
that ``nerf-edu poses`` estimates from these images can then be compared with the truth.

>>> import tempfile, pathlib
>>> c2w = synthetic_capture(pathlib.Path(tempfile.mkdtemp()), n_views=3, size=16)
>>> c2w.shape
(3, 4, 4)
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nerf_edu.data.scenes import CAMERA_ANGLE_X, Box, Sphere, look_at, render_view

__all__ = ["CAPTURE_SHAPES", "capture_cameras", "synthetic_capture"]

#: Objects with a non-repeating texture ("noise", which feature detectors can match across
#: views, unlike stripes or checkers) on a textured table top, inside [-1.6, 1.6]^2 x [-0.7, 1].
CAPTURE_SHAPES = (
    Box((0.0, 0.0, -0.62), (1.6, 1.6, 0.08), (0.85, 0.75, 0.6), "noise", 3.0),
    Sphere((0.55, 0.1, -0.04), 0.5, (0.9, 0.35, 0.25), "noise", 4.0),
    Sphere((-0.6, 0.45, -0.14), 0.4, (0.3, 0.45, 0.95), "noise", 5.0),
    Box((-0.2, -0.7, -0.29), (0.38, 0.3, 0.25), (0.3, 0.8, 0.35), "noise", 4.0),
    Box((0.35, 0.85, -0.24), (0.2, 0.2, 0.3), (0.95, 0.85, 0.3), "noise", 6.0),
)
#: Grey behind the scene (real captures have a background too, but its features do not matter).
BACKGROUND = (0.55, 0.55, 0.55)


def capture_cameras(n_views: int, radius: float = 4.0) -> np.ndarray:
    """(n_views, 4, 4) camera-to-world matrices (OpenGL) looking at the origin from two rings,
    at 20° and 40° elevation, alternating, evenly spaced in azimuth."""
    c2w = []
    for i in range(n_views):
        el = math.radians(20.0 + 20.0 * (i % 2))
        az = 2.0 * math.pi * i / n_views
        pos = radius * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az),
                                 math.sin(el)])
        c2w.append(look_at(pos, target=(0.0, 0.0, -0.3)))
    return np.stack(c2w)


def synthetic_capture(out: str | Path, n_views: int = 24, size: int = 256,
                      camera_angle_x: float = CAMERA_ANGLE_X, supersample: int = 1) -> np.ndarray:
    """Render :data:`CAPTURE_SHAPES` from :func:`capture_cameras` as ``size`` x ``size`` RGB PNGs
    ``out/view_000.png`` ... (the folder is created; one ray per pixel unless ``supersample``)
    and return their true camera-to-world matrices (n_views, 4, 4), OpenGL convention, in the
    scene's frame (z up)."""
    from PIL import Image

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    c2w = capture_cameras(n_views)
    bg = np.asarray(BACKGROUND, dtype=np.float32)
    for i, m in enumerate(c2w):
        rgba = render_view(CAPTURE_SHAPES, m, size, size, camera_angle_x, supersample)
        rgb = rgba[..., :3] * rgba[..., 3:] + bg * (1.0 - rgba[..., 3:])
        Image.fromarray(np.clip(np.round(rgb * 255), 0, 255).astype(np.uint8)).save(
            out / f"view_{i:03d}.png")
    return c2w
