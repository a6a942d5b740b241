"""Per-frame data of an avatar run, made when a frame is first used and kept within a budget.

A training step draws rays from a few random frames; each needs its image, its tracked mesh,
and two structures built from the mesh: the nearest-triangle tree
(:func:`nerf_edu.avatar.bvh.make_bvh`) and the conservative voxel band
(:class:`nerf_edu.avatar.band.BandGrid`). Nothing is prepared for all frames before the first
step: :class:`FrameStore` reads a frame's files on first use (through
:class:`nerf_edu.avatar.insta.InstaFrames`, which keeps images as uint8 and meshes as float32)
and builds its :class:`FrameGeometry` then, keeping the most recently used ones within a byte
budget (``cache_mb``). Start-up therefore costs the same for 40 frames or 2000, and memory
grows only with what the frames themselves hold.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from nerf_edu.avatar.band import BandGrid, RaySamples, march_rays
from nerf_edu.avatar.bvh import MeshBVH, make_bvh
from nerf_edu.avatar.deform import (
    DEFORMATIONS,
    INSTA_DISTANCE_THRESHOLD_M,
    insta_frames,
    triangle_adjacency,
    triangle_frames,
)
from nerf_edu.avatar.insta import InstaFrames
from nerf_edu.render.rays import pixel_rays

__all__ = ["FrameGeometry", "FrameStore", "RayBatch"]


class FrameGeometry(NamedTuple):
    """What one frame's rays need besides its image: ``index`` (nearest triangle of the frame's
    mesh), ``grid`` (its voxel band), ``vertices`` (V, 3) float64 on the device, ``pixels`` the
    rectangle ``(x0, y0, x1, y1)`` of pixels whose rays can reach the band, and the seconds the
    build took."""

    index: object
    grid: BandGrid
    vertices: Tensor
    pixels: tuple[int, int, int, int]
    seconds: float

    @property
    def nbytes(self) -> int:
        return int(self.index.nbytes + self.grid.nbytes + self.vertices.numel() * 8)


class RayBatch(NamedTuple):
    """Rays of one or more frames with their samples: ``samples`` (packed, ray ids into this
    batch), ``colour`` (R, 3) and ``alpha`` (R,) targets in [0, 1], ``expression`` (R, K) of
    each ray's frame, ``frame`` (R,) frame index and ``pixel`` (R,) pixel index y·W + x."""

    samples: RaySamples
    colour: Tensor
    alpha: Tensor
    expression: Tensor
    frame: Tensor
    pixel: Tensor


class FrameStore:
    """The frames of one split, for marching: geometry built on first use, an LRU cache of it
    within ``cache_mb`` megabytes, and counters of the work (:attr:`stats`).

    ``frames`` an :class:`~nerf_edu.avatar.insta.InstaFrames`; ``deform`` maps samples into the
    canonical space (False: the static baseline keeps world points) by ``deformation`` (one of
    :data:`~nerf_edu.avatar.deform.DEFORMATIONS`: the nearest triangle's affine frame, or
    INSTA's blend over it and its neighbours); ``threshold`` metres;
    ``n_samples`` per ray before the skip; ``cell`` the band's voxel size (metres);
    ``backend`` the nearest-triangle index (:func:`~nerf_edu.avatar.bvh.bvh_backend`).
    """

    def __init__(self, frames: InstaFrames, *, device: torch.device | str = "cpu",
                 deform: bool = True, threshold: float = INSTA_DISTANCE_THRESHOLD_M,
                 n_samples: int = 32, cell: float = 0.01, cache_mb: float = 1024.0,
                 backend: str = "auto", occlusion: bool = True,
                 deformation: str = "affine") -> None:
        if deformation not in DEFORMATIONS:
            raise ValueError(f"FrameStore: 'deformation' must be one of {DEFORMATIONS}, got "
                             f"{deformation!r}; use one of those")
        self.frames = frames
        self.device = torch.device(device)
        self.deform, self.threshold, self.n_samples = deform, float(threshold), int(n_samples)
        self.cell, self.backend, self.occlusion = float(cell), backend, bool(occlusion)
        self.deformation = deformation
        self.cache_bytes = int(cache_mb * 2**20)
        self.triangles = torch.as_tensor(frames.triangles, dtype=torch.long, device=self.device)
        canonical = torch.as_tensor(frames.canonical, dtype=torch.float64)
        frames_of = insta_frames if deformation == "insta" else triangle_frames
        self.canonical = frames_of(canonical, frames.triangles) if deform else None
        self.adjacency = (torch.from_numpy(triangle_adjacency(frames.triangles)).to(self.device)
                          if deform and deformation == "insta" else None)
        if self.canonical is not None:
            self.canonical = type(self.canonical)(*(x.to(self.device) for x in self.canonical))
        self._cache: OrderedDict[int, FrameGeometry] = OrderedDict()
        self._window: int | None = None
        self._shuffles: dict[tuple[int, int], list[int]] = {}
        self._lock = threading.Lock()
        self.stats = {"geometry_builds": 0, "geometry_seconds": 0.0, "march_seconds": 0.0,
                      "rays": 0, "samples": 0, "candidates": 0, "kept": 0, "queries": 0}

    def __len__(self) -> int:
        return len(self.frames)

    #: What the cached geometry depends on; the other options only change how rays are marched.
    GEOMETRY_OPTIONS = ("device", "threshold", "cell", "backend")

    def with_options(self, **options) -> FrameStore:
        """This store if ``options`` (constructor arguments) are already its own, else a new
        store on the same frames (nothing read twice) that also shares the cache of trees
        and bands when the options they depend on (:data:`GEOMETRY_OPTIONS`) are the same —
        e.g. the static baseline marching the avatar's frames in world space."""
        mine = {"device": self.device, "deform": self.deform, "threshold": self.threshold,
                "n_samples": self.n_samples, "cell": self.cell,
                "cache_mb": self.cache_bytes / 2**20, "backend": self.backend,
                "occlusion": self.occlusion, "deformation": self.deformation}
        if "device" in options:
            options["device"] = torch.device(options["device"])
        if all(mine[k] == v for k, v in options.items()):
            return self
        store = FrameStore(self.frames, **{**mine, **options})
        if all(mine[k] == getattr(store, k) for k in self.GEOMETRY_OPTIONS):
            store._cache, store._lock = self._cache, self._lock
        return store

    @property
    def intrinsics(self):
        return self.frames.intrinsics

    @property
    def cached_bytes(self) -> int:
        return sum(g.nbytes for g in self._cache.values())

    def geometry(self, j: int) -> FrameGeometry:
        """Frame ``j``'s :class:`FrameGeometry`, built on first use (and again after the cache
        let it go)."""
        j = int(j)
        with self._lock:
            if j in self._cache:
                self._cache.move_to_end(j)
                return self._cache[j]
        t0 = time.perf_counter()
        vertices = self.frames.frame(j).vertices.astype(np.float64)
        index = make_bvh(vertices, self.frames.triangles, device=self.device,
                         backend=self.backend)
        grid = BandGrid.build(index, vertices, self.threshold, cell=self.cell)
        geo = FrameGeometry(index, grid, torch.from_numpy(vertices).to(self.device),
                            grid.pixel_box(self.intrinsics, self.frames.c2w[j]),
                            time.perf_counter() - t0)
        with self._lock:
            self.stats["geometry_builds"] += 1
            self.stats["geometry_seconds"] += geo.seconds
            self.stats["queries"] += grid.n_queries
            self._cache[j] = geo
            self._cache.move_to_end(j)
            while len(self._cache) > 1 and self.cached_bytes > self.cache_bytes:
                self._cache.popitem(last=False)
        return geo

    def target(self, j: int, pixels: Tensor, background: Tensor | float = 1.0
               ) -> tuple[Tensor, Tensor]:
        """``(colour (R, 3), alpha (R,))`` of frame ``j`` at pixel indices ``pixels`` (R,)."""
        frame = self.frames.frame(j)
        idx = pixels.cpu().numpy()
        colour = torch.from_numpy(frame.image.reshape(-1, 3)[idx]).to(self.device).float() / 255
        alpha = torch.from_numpy(frame.alpha.reshape(-1)[idx]).to(self.device).float() / 255
        return colour, alpha

    def march(self, j: int, pixels: Tensor, jitter: Tensor | None = None,
              camera: tuple | None = None) -> RaySamples:
        """Samples of frame ``j``'s rays through pixel indices ``pixels`` (R,) (centres).
        ``camera``: ``(c2w, intrinsics)`` of another camera (OpenGL camera-to-world (4, 4),
        an :class:`~nerf_edu.render.Intrinsics`; pixel indices y·w + x of its image) to march
        instead of the frame's own — frame ``j`` still gives the mesh and its band."""
        geo = self.geometry(j)
        t0 = time.perf_counter()
        if camera is None:
            intrinsics, c2w = self.intrinsics, self.frames.c2w[j]
        else:
            c2w, intrinsics = np.asarray(camera[0], dtype=np.float64), camera[1]
        w = intrinsics.w
        xy = torch.stack([pixels % w, torch.div(pixels, w, rounding_mode="floor")], -1)
        c2w = torch.as_tensor(c2w, dtype=torch.float64, device=self.device)
        o, d = pixel_rays(intrinsics, c2w, xy.to(self.device))
        s = march_rays(o, d, geo.index, geo.grid, geo.vertices, self.triangles,
                       self.canonical, n_samples=self.n_samples, threshold=self.threshold,
                       jitter=jitter, occlusion=self.occlusion, deformation=self.deformation,
                       adjacency=self.adjacency)
        self.stats["march_seconds"] += time.perf_counter() - t0
        self.stats["rays"] += s.n_rays
        self.stats["samples"] += s.n_samples
        self.stats["candidates"] += s.n_candidates
        self.stats["kept"] += s.n_kept
        self.stats["queries"] += s.n_candidates
        return s

    def batch(self, frames: list[int], pixels: list[Tensor], jitter: bool,
              generator: torch.Generator | None = None) -> RayBatch:
        """One :class:`RayBatch` of the rays through ``pixels[k]`` of frame ``frames[k]``,
        jittered (stratified) with ``generator`` when ``jitter``."""
        parts, offset = [], 0
        colour, alpha, expr, frame_ids = [], [], [], []
        for j, pix in zip(frames, pixels, strict=True):
            xi = (torch.rand(len(pix), self.n_samples, generator=generator, device=self.device,
                             dtype=torch.float64) if jitter else None)
            s = self.march(j, pix, xi)
            parts.append(s._replace(ray_indices=s.ray_indices + offset))
            offset += len(pix)
            c, a = self.target(j, pix)
            colour.append(c)
            alpha.append(a)
            e = torch.from_numpy(self.frames.frame(j).expression).to(self.device)
            expr.append(e.expand(len(pix), -1))
            frame_ids.append(torch.full((len(pix),), int(j), device=self.device))
        samples = RaySamples(
            torch.cat([p.points for p in parts]), torch.cat([p.directions for p in parts]),
            torch.cat([p.ray_indices for p in parts]), torch.cat([p.t_starts for p in parts]),
            torch.cat([p.t_ends for p in parts]), offset, sum(p.n_samples for p in parts),
            sum(p.n_candidates for p in parts))
        return RayBatch(samples, torch.cat(colour), torch.cat(alpha), torch.cat(expr),
                        torch.cat(frame_ids), torch.cat([p.to(self.device) for p in pixels]))

    def window_size(self) -> int:
        """How many frames' geometry the cache holds (at least one): the size of the window of
        frames a training step draws from when the sequence is longer (:meth:`window`). Every
        frame's geometry costs about the same: the tree of a mesh of this size
        (:meth:`~nerf_edu.avatar.bvh.MeshBVH.bytes_for`), its float64 vertices and a band of
        at most 64 KiB."""
        if self._window is None:
            n_v, n_f = len(self.frames.canonical), len(self.frames.triangles)
            per_frame = MeshBVH.bytes_for(n_v, n_f) + 24 * n_v + 2**16
            self._window = max(1, min(len(self), self.cache_bytes // per_frame))
        return self._window

    def window(self, step: int, seed: int = 0) -> list[int]:
        """The frames step ``step`` may draw its rays from: all of them when their geometry
        fits the cache; otherwise :meth:`window_size` consecutive frames of an endless
        sequence of shuffles of all frames (one per epoch, from ``seed``), moved on by one
        frame per step — a shuffle buffer. Each frame then enters the window once per epoch
        of ``len(self)`` steps and stays for ``window_size`` steps, so over an epoch every
        frame is drawn equally often, while a step builds at most one new frame's tree
        instead of one per frame it draws. A function of ``step`` alone: nothing to save
        for a resume."""
        n, w = len(self), self.window_size()
        if w >= n:
            return list(range(n))
        out = []
        for pos in range(step, step + w):
            epoch, r = divmod(pos, n)
            key = (int(seed), epoch)
            if key not in self._shuffles:
                if len(self._shuffles) > 4:
                    self._shuffles.clear()
                g = torch.Generator().manual_seed(int(seed) * 1_000_003 + epoch)
                self._shuffles[key] = torch.randperm(n, generator=g).tolist()
            out.append(self._shuffles[key][r])
        return out

    def random_pixels(self, j: int, n: int, generator: torch.Generator | None = None
                      ) -> Tensor:
        """``n`` pixel indices of frame ``j`` drawn uniformly from the rectangle of pixels whose
        rays can reach the band (:meth:`~nerf_edu.avatar.band.BandGrid.pixel_box`)."""
        x0, y0, x1, y1 = self.geometry(j).pixels
        if x1 <= x0 or y1 <= y0:
            x0, y0, x1, y1 = 0, 0, self.intrinsics.w, self.intrinsics.h
        x = torch.randint(x0, x1, (n,), generator=generator, device=self.device)
        y = torch.randint(y0, y1, (n,), generator=generator, device=self.device)
        return y * self.intrinsics.w + x

    def ray_fraction(self, j: int) -> float:
        """Fraction of frame ``j``'s pixels inside its band rectangle."""
        x0, y0, x1, y1 = self.geometry(j).pixels
        return max(x1 - x0, 0) * max(y1 - y0, 0) / (self.intrinsics.w * self.intrinsics.h)
