r"""Camera paths and videos of a trained run: ``nerf-edu render RUN --path orbit|spiral``.

A video of a radiance field is a path of cameras rendered frame by frame, as instant-ngp's
camera-path editor and nerfstudio's ``ns-render`` make them. Two paths are built from the
training cameras alone, so they suit a synthetic scene with :math:`+z` up as well as a real
capture (the fox) whose up direction is whatever its ``transforms.json`` says:

* :func:`orbit_path` — a circle about the scene centre (the centre of the scene box). Its
  axis is the training cameras' mean up vector :math:`\hat{\mathbf u} \propto \sum_i
  \mathbf y_i` (the second column of each camera-to-world matrix); its radius is their mean
  distance :math:`\bar r = \tfrac1N \sum_i \lVert \mathbf p_i - \mathbf c \rVert` to the centre
  and its elevation their mean elevation :math:`\bar\varepsilon = \tfrac1N \sum_i
  \arcsin\bigl(\hat{\mathbf u}\cdot(\mathbf p_i - \mathbf c) / \lVert\mathbf p_i - \mathbf c
  \rVert\bigr)`. Frame :math:`k` of :math:`N` is at azimuth :math:`\varphi_0 + 2\pi k/N` (so the
  video loops), :math:`\varphi_0` the first training camera's, and looks at the centre with
  :math:`\hat{\mathbf u}` up.
* :func:`spiral_path` — LLFF's ``render_path_spiral`` (also nerfstudio's spiral): about the
  *mean camera* (mean position :math:`\bar{\mathbf p}`, mean viewing direction, mean up), the
  camera moves to :math:`\bar{\mathbf p} + R\,(r_x \cos\theta,\ -r_y \sin\theta,\ -r_z
  \sin(\theta/2))` for :math:`\theta \in [0, 4\pi)` (two turns, a loop), :math:`r_{x,y,z}` the
  90th percentiles of the training positions' offsets from :math:`\bar{\mathbf p}` along the
  mean camera's axes :math:`R`, and looks at the focus point: the scene centre's depth along
  the mean viewing direction (LLFF focuses at a depth from the near and far bounds; a scene
  box is what these datasets give).

Both give OpenGL camera-to-world matrices (camera looks down :math:`-z`, :math:`+y` up), as
:meth:`RunScene.render <nerf_edu.view.scene.RunScene.render>` takes them; :func:`path_intrinsics`
scales the first training camera to the video's size. :func:`write_video` renders every frame
and writes an H.264 mp4 through imageio's ffmpeg (into a temporary file renamed when done, so
an error or Ctrl-C leaves no half-written video).

>>> from nerf_edu.data.scenes import camera_positions, look_at
>>> train = np.stack([look_at(p) for p in camera_positions("train", 24)])
>>> orbit = orbit_path(train, 8, center=(0.0, 0.0, 0.0))
>>> orbit.shape, np.allclose(np.linalg.norm(orbit[:, :3, 3], axis=1), 4.0)
((8, 4, 4), True)
"""

from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from nerf_edu.render import Intrinsics
from nerf_edu.view.scene import look_at_c2w

__all__ = ["PATHS", "camera_path", "frame_count", "mean_up", "orbit_path", "path_intrinsics",
           "render_path_video", "spiral_path", "write_video"]

#: The camera paths of ``nerf-edu render --path``.
PATHS = ("orbit", "spiral")
#: H.264 constant rate factor of the videos (0 = lossless, 23 = x264's default; 10 is what
#: imageio's quality 8 of 10 gives: nearly lossless, small files at these sizes).
CRF_QUALITY = 8


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not n > 1e-12:
        raise ValueError(f"{what}: the training cameras give no direction (zero length)")
    return v / n


def _check_poses(c2w) -> np.ndarray:
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.ndim != 3 or c2w.shape[1:] not in ((4, 4), (3, 4)) or len(c2w) < 1:
        raise ValueError(f"camera path: expected (N, 4, 4) camera-to-world matrices, got shape "
                         f"{c2w.shape}")
    return c2w


def mean_up(c2w) -> np.ndarray:
    """The training cameras' mean up vector (unit length): the normalised sum of the second
    columns of their camera-to-world matrices."""
    return _unit(_check_poses(c2w)[:, :3, 1].sum(axis=0), "mean up vector")


def frame_count(seconds: float, fps: float) -> int:
    """Frames of a video of ``seconds`` at ``fps``: round(seconds·fps) (a ValueError below 1).

    >>> frame_count(1, 4), frame_count(2.5, 24)
    (4, 60)
    """
    if not (math.isfinite(seconds) and seconds > 0 and math.isfinite(fps) and fps > 0):
        raise ValueError(f"seconds and fps must be positive numbers, got {seconds} and {fps}")
    n = round(seconds * fps)
    if n < 1:
        raise ValueError(f"{seconds} s at {fps} fps is no frame; use at least {1 / fps:.3g} s")
    return int(n)


def orbit_path(c2w, n_frames: int, *, center, up=None, radius: float | None = None,
               elevation: float | None = None) -> np.ndarray:
    r"""(N, 4, 4) float64 cameras on a circle about ``center`` (see the module docstring).

    c2w: (M, 4, 4) training cameras; ``up``, ``radius`` and ``elevation`` (radians) default to
    their mean up vector, mean distance to ``center`` and mean elevation above the plane
    through ``center`` perpendicular to ``up``.
    """
    c2w = _check_poses(c2w)
    if n_frames < 1:
        raise ValueError(f"orbit_path: n_frames must be >= 1, got {n_frames}")
    c = np.asarray(center, dtype=np.float64)
    u = mean_up(c2w) if up is None else _unit(np.asarray(up, dtype=np.float64), "up")
    offsets = c2w[:, :3, 3] - c
    dist = np.linalg.norm(offsets, axis=1)
    if not (dist > 1e-12).all():
        raise ValueError("orbit_path: a training camera sits at the scene centre; pass center")
    r = float(dist.mean()) if radius is None else float(radius)
    el = float(np.arcsin(np.clip(offsets @ u / dist, -1, 1)).mean()) if elevation is None \
        else float(elevation)
    # azimuth 0 at the first training camera (its offset projected onto the orbit's plane)
    e1 = offsets[0] - (offsets[0] @ u) * u
    if np.linalg.norm(e1) < 1e-9 * dist[0]:  # the first camera looks straight along up
        e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 = _unit(e1, "orbit_path azimuth")
    e2 = np.cross(u, e1)  # counter-clockwise seen from above (right-handed about up)
    phi = 2 * np.pi * np.arange(n_frames) / n_frames
    ring = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    positions = c + r * (math.cos(el) * ring + math.sin(el) * u)
    return np.stack([look_at_c2w(p, c, u) for p in positions])


def spiral_path(c2w, n_frames: int, *, center, rotations: float = 2.0, z_rate: float = 0.5,
                percentile: float = 90.0) -> np.ndarray:
    r"""(N, 4, 4) float64 cameras on LLFF's spiral about the mean training camera (see the
    module docstring), looking at the focus point on its viewing axis at the depth of
    ``center``. ``rotations`` turns with ``z_rate`` forward-and-back cycles per turn
    (LLFF: 2 and 0.5, so the path closes); radii from the ``percentile`` of the offsets."""
    c2w = _check_poses(c2w)
    if n_frames < 1:
        raise ValueError(f"spiral_path: n_frames must be >= 1, got {n_frames}")
    c = np.asarray(center, dtype=np.float64)
    positions = c2w[:, :3, 3]
    mean_pos = positions.mean(axis=0)
    u = mean_up(c2w)
    forward = -c2w[:, :3, 2].sum(axis=0)  # cameras look down -z
    if np.linalg.norm(forward) < 1e-6 * len(c2w):  # views from all around: face the centre
        forward = c - mean_pos
        if np.linalg.norm(forward) < 1e-9:
            forward = -c2w[0, :3, 2]
    forward = _unit(forward, "mean viewing direction")
    mean_cam = look_at_c2w(mean_pos, mean_pos + forward, u)
    rot = mean_cam[:3, :3]
    radii = np.percentile(np.abs((positions - mean_pos) @ rot), percentile, axis=0)
    # focus: the scene centre's depth along the mean viewing direction (at least a tenth of
    # the mean distance to it, should the centre lie behind the mean camera)
    depth = max(float((c - mean_pos) @ forward),
                0.1 * float(np.linalg.norm(positions - c, axis=1).mean()), 1e-6)
    focus = mean_pos + depth * forward
    theta = 2 * np.pi * rotations * np.arange(n_frames) / n_frames
    local = np.stack([np.cos(theta), -np.sin(theta), -np.sin(theta * z_rate)], axis=1) * radii
    return np.stack([look_at_c2w(mean_pos + rot @ q, focus, u) for q in local])


def camera_path(kind: str, c2w, n_frames: int, *, center) -> np.ndarray:
    """The path ``kind`` (one of :data:`PATHS`) of ``n_frames`` cameras from the training
    cameras ``c2w`` about the scene centre ``center``."""
    if kind == "orbit":
        return orbit_path(c2w, n_frames, center=center)
    if kind == "spiral":
        return spiral_path(c2w, n_frames, center=center)
    raise ValueError(f"path: unknown camera path '{kind}'; use one of {', '.join(PATHS)}")


def path_intrinsics(camera: Intrinsics, size: tuple[int, int] | None = None,
                    downscale: float | None = None) -> Intrinsics:
    """The training camera ``camera`` for a video of ``size`` = (w, h) pixels, or shrunk
    ``downscale`` times (w and h rounded down to even numbers, as H.264's 4:2:0 colour needs).

    Square pixels and the horizontal field of view are kept: the focal lengths scale with the
    width and a different aspect ratio crops or extends the image about the principal point.

    >>> k = Intrinsics(100.0, 100.0, 50.0, 40.0, 100, 80)
    >>> path_intrinsics(k, downscale=3)
    Intrinsics(fx=32.0, fy=32.0, cx=16.0, cy=13.0, w=32, h=26)
    """
    if size is not None and downscale is not None:
        raise ValueError("pass size or downscale, not both")
    if size is None:
        d = 1.0 if downscale is None else float(downscale)
        if not (math.isfinite(d) and d >= 1):
            raise ValueError(f"downscale: must be a number >= 1, got {downscale}")
        size = (max(2, int(camera.w / d) // 2 * 2), max(2, int(camera.h / d) // 2 * 2))
    w, h = size
    s = w / camera.w
    return Intrinsics(camera.fx * s, camera.fy * s, w / 2 + (camera.cx - camera.w / 2) * s,
                      h / 2 + (camera.cy - camera.h / 2) * s, int(w), int(h))


def write_video(path: str | Path, frames: Iterable[np.ndarray], fps: float, *,
                n_frames: int | None = None, show_progress: bool = True,
                on_frame: Callable[[int], None] | None = None) -> Path:
    """Write the (H, W, 3) float RGB ``frames`` (in [0, 1]) as an H.264 mp4 at ``fps``.

    The video goes to a temporary file beside ``path`` that is renamed to ``path`` once the
    last frame is written; an error or an interrupt removes it, so ``path`` is either the whole
    video or untouched. ``n_frames`` sizes the progress bar. Returns ``path``.
    """
    import imageio.v2 as imageio

    from nerf_edu.instrument import progress

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.partial-{os.getpid()}.mp4")
    writer = None
    try:
        for i, frame in enumerate(progress(frames, total=n_frames, desc=f"render {path.name}",
                                           unit="frame", disable=not show_progress)):
            rgb = np.clip(np.round(np.asarray(frame, dtype=np.float64) * 255), 0, 255)
            if writer is None:
                writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps,
                                            codec="libx264", quality=CRF_QUALITY,
                                            pixelformat="yuv420p", macro_block_size=2,
                                            ffmpeg_log_level="error")
            writer.append_data(rgb.astype(np.uint8))
            if on_frame is not None:
                on_frame(i)
        if writer is None:
            raise ValueError("write_video: no frames to write")
        writer.close()
        writer = None
        os.replace(tmp, path)
    finally:
        if writer is not None:
            with contextlib.suppress(Exception):
                writer.close()
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    return path


def render_path_video(scene, kind: str, out: str | Path, *, seconds: float, fps: float,
                      size: tuple[int, int] | None = None, downscale: float | None = None,
                      show_progress: bool = True) -> dict:
    """Render the camera path ``kind`` of the :class:`~nerf_edu.view.scene.RunScene`
    ``scene`` — ``seconds`` · ``fps`` frames about the centre of its scene box, the first
    training camera's intrinsics at ``size`` or ``downscale`` (:func:`path_intrinsics`) — to
    the mp4 ``out``. An avatar run (:class:`~nerf_edu.view.scene.AvatarRunScene`) plays its
    test frames (tracked pose and expression) in turn while the camera moves: video frame
    ``i`` shows test frame ``i mod frames``. Returns ``{"path", "frames", "width", "height",
    "fps", "seconds"}`` (``seconds``: of rendering)."""
    import time

    n = frame_count(seconds, fps)
    train_c2w, train_k = scene.cameras("train")
    center = scene.aabb.mean(axis=0)
    cameras = camera_path(kind, train_c2w, n, center=center)
    k = path_intrinsics(train_k[0], size=size, downscale=downscale)
    animated = getattr(scene, "kind", "nerf") == "avatar"

    def frames():
        for i, c2w in enumerate(cameras):
            yield scene.render(c2w, k, frame=i % scene.frames if animated else None)

    start = time.perf_counter()
    write_video(out, frames(), fps, n_frames=n, show_progress=show_progress)
    return {"path": Path(out), "frames": n, "width": k.w, "height": k.h, "fps": fps,
            "seconds": time.perf_counter() - start}
