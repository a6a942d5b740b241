"""Training the head avatar (Chapter 7): `nerf-edu train` with no arguments.

The loop reads top to bottom — sample rays → gather their kept samples → query the field →
composite → loss → step → log. Everything that does not change during training is computed
once per frame before the loop (:func:`prepare_split`): the rays, the nearest triangle of every
sample, the skip of samples far from the mesh, the map into canonical space. A training step is
then only the field and the compositing, which is what makes CPU training take minutes.

Loss (INSTA): Huber on the colour composited over a *random* background (so the field cannot
paint the background into the head) plus a mask term on the opacity,

.. math::
    \\mathcal L = \\mathrm{Huber}_\\delta\\bigl(\\hat C_r, \\alpha_r C_r + (1 - \\alpha_r)
    \\mathbf b_r\\bigr) + \\lambda_m\\,(\\hat O_r - \\alpha_r)^2,

with :math:`\\mathbf b_r \\sim U[0,1]^3` per ray. Adam as instant-ngp (β = (0.9, 0.99),
ε = 1e-15), learning rate decayed exponentially.

A run folder holds ``config.json`` (:class:`AvatarConfig`), ``metrics.json`` (one record per
evaluation: step, seconds, PSNR, SSIM, samples/s, fraction of samples dropped),
``checkpoints/`` (atomic, :mod:`nerf_edu.train.checkpoint`) and ``renders/``.

>>> import tempfile
>>> cfg = AvatarConfig(scene_size=24, scene_frames=8, scene_test=2, steps=4, eval_every=4,
...                    batch_rays=64, n_samples=12, workers=1)
>>> result = train_avatar(cfg, show_progress=False)
>>> sorted(k for k in result.final if k in {"psnr", "ssim", "step"})
['psnr', 'ssim', 'step']
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from nerf_edu.avatar.deform import INSTA_DISTANCE_THRESHOLD_M, triangle_frames
from nerf_edu.avatar.field import (
    CONDITIONING,
    DEFAULT_AVATAR_CONFIG,
    AvatarField,
    NearMeshGrid,
    frame_samples,
    mouth_region,
    render_samples,
)
from nerf_edu.avatar.groundtruth import camera_rays
from nerf_edu.avatar.insta import InstaSplit, load_insta
from nerf_edu.avatar.nearest import NearestTriangle
from nerf_edu.instrument import Report, Stopwatch, progress, record
from nerf_edu.train.checkpoint import save_checkpoint
from nerf_edu.train.config import JsonConfig
from nerf_edu.train.metrics import psnr, ssim
from nerf_edu.train.runs import (
    StepGuard,
    lock_run_dir,
    open_run,
    prepare_run_dir,
    read_checkpoint,
    read_run_config,
    restore,
    snapshot,
    take_step,
    write_png,
)
from nerf_edu.train.trainer import resolve_device

__all__ = [
    "AVATAR_MODELS",
    "AvatarConfig",
    "AvatarResult",
    "PreparedSplit",
    "build_field",
    "evaluate_avatar",
    "evaluate_avatar_run",
    "frame_target",
    "is_avatar_run",
    "is_insta_folder",
    "load_avatar_data",
    "load_avatar_run",
    "main_job",
    "prepare_split",
    "render_avatar_run",
    "render_frame",
    "side_by_side",
    "train_avatar",
]

#: ``avatar``: INSTA's deformed field; ``static``: a NeRF on world points, no expression.
AVATAR_MODELS = ("avatar", "static")
#: Options that may change when a run is resumed: bookkeeping, and the optimisation's batch
#: and learning rate (what a NaN or out-of-memory stop asks to lower); not the model.
RESUMABLE = {"steps", "device", "eval_every", "eval_frames", "checkpoint_every",
             "keep_checkpoints", "workers", "lr", "batch_rays"}


class AvatarError(ValueError):
    """A run cannot start or continue as asked; the message says what to change."""


@dataclass
class AvatarConfig(JsonConfig):
    """Everything that defines an avatar run (defaults: the main job, a few minutes on 2 CPU
    cores: the built-in head at 64 px, 40 frames, of which the last 8 are the test split)."""

    data: str | None = None
    allow_outside_paths: bool = False
    scene_size: int = 64
    scene_frames: int = 40
    scene_test: int = 8
    model: str = "avatar"
    expression: str = "mouth"
    field: dict | None = None
    n_samples: int = 32
    threshold: float = INSTA_DISTANCE_THRESHOLD_M
    train_frames: int | None = None
    steps: int = 500
    batch_rays: int = 1024
    lr: float = 1e-2
    lr_final: float = 1e-3
    huber_delta: float = 0.1
    mask_weight: float = 0.1
    random_background: bool = True
    jitter: bool = True
    seed: int = 0
    device: str = "auto"
    eval_every: int = 100
    eval_frames: int = 0
    checkpoint_every: int = 250
    keep_checkpoints: int = 2
    workers: int = 2

    def __post_init__(self) -> None:
        from nerf_edu.train.config import (
            check_device,
            check_positive_ints,
            check_positive_numbers,
            check_scene_size,
        )

        if isinstance(self.eval_frames, bool) or not isinstance(self.eval_frames, int) or \
                self.eval_frames < 0:
            raise ValueError(f"eval_frames: must be an integer >= 0 (0 = every test frame), got "
                             f"{self.eval_frames!r}; use 0 or more")
        check_positive_ints(self, ("scene_frames", "n_samples", "steps", "batch_rays",
                                   "eval_every", "checkpoint_every", "keep_checkpoints",
                                   "workers", "scene_test"))
        check_scene_size("scene_size", self.scene_size)
        check_positive_numbers(self, ("lr", "lr_final", "threshold", "huber_delta"))
        if self.model not in AVATAR_MODELS:
            raise ValueError(f"model: must be one of {AVATAR_MODELS}, got {self.model!r}; use "
                             "one of those")
        if self.expression not in CONDITIONING:
            raise ValueError(f"expression: must be one of {CONDITIONING}, got "
                             f"{self.expression!r}; use one of those")
        if self.scene_frames < self.scene_test + 3:
            raise ValueError(f"scene_frames: needs at least scene_test + 3 = "
                             f"{self.scene_test + 3} frames (train, val, test); raise it")
        check_device(self.device)

    @property
    def method(self) -> str:
        if self.model == "static":
            return "static NeRF"
        return f"avatar (expression {self.expression})"


# --------------------------------------------------------------------------------------------
# Data: every frame's samples, once
# --------------------------------------------------------------------------------------------


class PreparedSplit(NamedTuple):
    r"""All kept samples of a split, packed ray by ray, frame by frame.

    Per sample (S): ``canonical`` / ``canonical_dirs`` (deformed model), ``world`` /
    ``world_dirs`` (static model), ``canonical_steps`` (:math:`\partial\mathbf p'/\partial t`,
    for jittering), ``t``, ``deltas``. Per ray with at least one sample (R):
    ``ray_start``, ``ray_count`` (its samples), ``ray_frame``, ``ray_pixel`` (index into
    H·W). Per frame (N): ``frame_rays`` (offsets into the rays, N + 1), ``expressions``
    (N, 16), ``images`` (N, H, W, 3), ``alpha`` (N, H, W). ``stats``: work counters."""

    canonical: torch.Tensor
    canonical_dirs: torch.Tensor
    canonical_steps: torch.Tensor
    world: torch.Tensor
    world_dirs: torch.Tensor
    t: torch.Tensor
    deltas: torch.Tensor
    ray_start: torch.Tensor
    ray_count: torch.Tensor
    ray_frame: torch.Tensor
    ray_pixel: torch.Tensor
    frame_rays: torch.Tensor
    expressions: torch.Tensor
    images: torch.Tensor
    alpha: torch.Tensor
    stats: dict

    def to(self, device) -> PreparedSplit:
        return PreparedSplit(*(x.to(device) if isinstance(x, torch.Tensor) else x for x in self))

    @property
    def n_frames(self) -> int:
        return len(self.expressions)


def _one_frame(split: InstaSplit, f: int, canon, n_samples: int, threshold: float):
    index = NearestTriangle(split.vertices[f], split.triangles)
    grid = NearMeshGrid.build(index, threshold)
    o, d = camera_rays(split.intrinsics, split.c2w[f])
    o, d = torch.from_numpy(o), torch.from_numpy(d)
    fs = frame_samples(o, d, index, triangle_frames(split.vertices[f], split.triangles), canon,
                       n_samples=n_samples, threshold=threshold, grid=grid)
    world = (o[fs.ray_indices] + fs.t.double()[:, None] * d[fs.ray_indices]).float()
    return fs, world, d[fs.ray_indices].float()


def _cache_file(split: InstaSplit, frames: list[int], n_samples: int, threshold: float) -> Path:
    from nerf_edu.data.scenes import scene_cache_dir

    # keyed by what the samples are computed from (not by file names or times): cameras,
    # tracked meshes, images and expressions of these frames, topology, canonical mesh
    h = hashlib.blake2b(digest_size=12)
    h.update(json.dumps([split.split, n_samples, threshold, repr(split.intrinsics), 4]).encode())
    for arr in (split.c2w[frames], split.vertices[frames], split.images[frames],
                split.alpha[frames], split.expressions[frames], split.triangles,
                split.canonical):
        arr = np.ascontiguousarray(arr)
        h.update(f"{arr.dtype}{arr.shape}".encode())
        h.update(memoryview(arr).cast("B"))
    return scene_cache_dir() / "avatar-samples" / f"{h.hexdigest()}.pt"


def prepare_split(split: InstaSplit, *, n_samples: int = 32,
                  threshold: float = INSTA_DISTANCE_THRESHOLD_M, frames: list[int] | None = None,
                  workers: int = 2, show_progress: bool = True, cache: bool = True
                  ) -> PreparedSplit:
    """Samples of every frame of ``split`` (or of ``frames``): rays of every pixel,
    ``n_samples`` per ray, kept within ``threshold`` of the frame's mesh, mapped to canonical
    space. Results are cached on disk under the scene cache (keyed by folder, split, frames
    and settings), since the exact nearest-triangle queries dominate the cost."""
    frames = list(range(len(split))) if frames is None else [int(f) for f in frames]
    path = _cache_file(split, frames, n_samples, threshold) if cache else None
    if path is not None and path.is_file():
        try:
            return PreparedSplit(**torch.load(path, weights_only=True))
        except Exception:  # a damaged cache entry (it is only a cache) is computed again
            path.unlink(missing_ok=True)
    canon = triangle_frames(split.canonical, split.triangles)
    hw = split.intrinsics.h * split.intrinsics.w
    with Stopwatch() as sw, ThreadPoolExecutor(max(1, workers)) as pool:
        jobs = pool.map(lambda f: _one_frame(split, f, canon, n_samples, threshold), frames)
        results = list(progress(jobs, total=len(frames), desc=f"samples ({split.split})",
                                disable=not show_progress))
    parts: dict[str, list] = {k: [] for k in ("canonical", "canonical_dirs",
                                              "canonical_steps", "world",
                                              "world_dirs", "t", "deltas", "ray_count",
                                              "ray_frame", "ray_pixel")}
    frame_rays, n_all, n_cand = [0], 0, 0
    for j, (fs, world, wdirs) in enumerate(results):
        rays, counts = torch.unique_consecutive(fs.ray_indices, return_counts=True)
        parts["canonical"].append(fs.points)
        parts["canonical_dirs"].append(fs.directions)
        parts["canonical_steps"].append(fs.steps)
        parts["world"].append(world)
        parts["world_dirs"].append(wdirs)
        parts["t"].append(fs.t)
        parts["deltas"].append(fs.deltas)
        parts["ray_count"].append(counts)
        parts["ray_frame"].append(torch.full_like(rays, j))
        parts["ray_pixel"].append(rays)
        frame_rays.append(frame_rays[-1] + len(rays))
        n_all += fs.n_samples
        n_cand += fs.n_candidates
    cat = {k: torch.cat(v) for k, v in parts.items()}
    ray_count = cat.pop("ray_count")
    ray_start = torch.cumsum(ray_count, 0) - ray_count
    n_kept = int(ray_count.sum())
    stats = {"samples": n_all, "candidates": n_cand, "kept": n_kept,
             "dropped": 1.0 - n_kept / max(n_all, 1), "rays": len(frames) * hw,
             "rays_with_samples": len(ray_count), "seconds": sw.seconds, "n_samples": n_samples,
             "threshold": threshold}
    prepared = PreparedSplit(
        canonical=cat["canonical"], canonical_dirs=cat["canonical_dirs"],
        canonical_steps=cat["canonical_steps"], world=cat["world"],
        world_dirs=cat["world_dirs"], t=cat["t"], deltas=cat["deltas"], ray_start=ray_start,
        ray_count=ray_count, ray_frame=cat["ray_frame"], ray_pixel=cat["ray_pixel"],
        frame_rays=torch.tensor(frame_rays), expressions=torch.from_numpy(
            split.expressions[frames]).float(), images=torch.from_numpy(split.images[frames]),
        alpha=torch.from_numpy(split.alpha[frames]), stats=stats)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        torch.save(prepared._asdict(), tmp)
        os.replace(tmp, path)
    return prepared


def load_avatar_data(config: AvatarConfig, show_progress: bool = True) -> dict:
    """The run's INSTA splits: ``config.data`` or the built-in head (generated and cached on
    first use). Returns ``{"root", "train", "test"}`` (:class:`InstaSplit`)."""
    if config.data is None:
        from nerf_edu.avatar.scene import ensure_head_scene

        root = ensure_head_scene(config.scene_size, config.scene_frames,
                                 n_test=config.scene_test,
                                 n_val=min(2, config.scene_test))
    else:
        root = Path(config.data)
    return {"root": Path(root), **{split: load_insta(root, split, load_seg=False,
                                                      load_depth=False,
                                                      allow_outside=config.allow_outside_paths)
                                   for split in ("train", "test")}}


def build_field(config: AvatarConfig, train: InstaSplit) -> AvatarField:
    """The field of ``config`` with its box (canonical mesh, or every tracked mesh for the
    static model, grown by the threshold) and mouth centre from the training data."""
    verts = train.canonical if config.model == "avatar" else train.vertices.reshape(-1, 3)
    m = config.threshold
    spec = {**DEFAULT_AVATAR_CONFIG, **(config.field or {})}
    spec["aabb"] = [(verts.min(0) - m).tolist(), (verts.max(0) + m).tolist()]
    spec["expression"] = config.expression if config.model == "avatar" else "none"
    spec["mouth_center"] = mouth_region(train.canonical).tolist()
    return AvatarField.from_config(spec)


# --------------------------------------------------------------------------------------------
# Rendering prepared rays
# --------------------------------------------------------------------------------------------


def _gather(data: PreparedSplit, rays: torch.Tensor, static: bool,
            generator: torch.Generator | None = None):
    r"""Samples of the given rays (global ids), packed: (points, dirs, local ray ids, deltas,
    t, per-sample expression). With ``generator``, each sample is jittered uniformly inside
    its segment, :math:`t + \xi\delta`, :math:`\xi \sim U[-\frac12, \frac12]`, and its point
    moved along :math:`\partial\mathbf p/\partial t` (stratified sampling, as NeRF trains)."""
    counts = data.ray_count[rays]
    starts = data.ray_start[rays]
    local = torch.repeat_interleave(torch.arange(len(rays), device=rays.device), counts)
    first = torch.cumsum(counts, 0) - counts
    idx = starts[local] + torch.arange(len(local), device=rays.device) - first[local]
    pts = (data.world if static else data.canonical)[idx]
    dirs = (data.world_dirs if static else data.canonical_dirs)[idx]
    expr = data.expressions[data.ray_frame[rays]][local]
    deltas, t = data.deltas[idx], data.t[idx]
    if generator is not None:
        shift = (torch.rand(len(idx), generator=generator, device=rays.device) - 0.5) * deltas
        step = (data.world_dirs if static else data.canonical_steps)[idx]
        pts = pts + shift[:, None] * step
        t = t + shift
    return pts, dirs, local, deltas, t, expr


@torch.no_grad()
def render_frame(field: AvatarField, data: PreparedSplit, j: int, static: bool,
                 background: float = 1.0, chunk: int = 8192) -> tuple[torch.Tensor, torch.Tensor]:
    """Image (H, W, 3) and opacity (H, W) of frame ``j`` of ``data``; rays without kept
    samples show the background."""
    h, w = data.images.shape[1:3]
    device = data.canonical.device
    image = torch.full((h * w, 3), float(background), device=device)
    opacity = torch.zeros(h * w, device=device)
    lo, hi = int(data.frame_rays[j]), int(data.frame_rays[j + 1])
    for s in range(lo, hi, chunk):
        rays = torch.arange(s, min(s + chunk, hi), device=device)
        pts, dirs, local, deltas, t, expr = _gather(data, rays, static)
        out = render_samples(field, pts, dirs, local, deltas, t, len(rays), expr, background)
        image[data.ray_pixel[rays]] = out.rgb
        opacity[data.ray_pixel[rays]] = out.opacity
    return image.reshape(h, w, 3).clamp(0, 1), opacity.reshape(h, w)


def frame_target(data: PreparedSplit, j: int, background: float = 1.0) -> torch.Tensor:
    """Frame ``j``'s ground-truth image (H, W, 3) composited over a grey level ``background``."""
    a = data.alpha[j][..., None]
    return data.images[j] * a + background * (1 - a)


@torch.no_grad()
def evaluate_avatar(field: AvatarField, data: PreparedSplit, static: bool,
                    frames: int | None = None) -> dict:
    """Mean PSNR / SSIM over the first ``frames`` frames (all when None), images over white:
    ``{"psnr", "ssim", "frames", "seconds", "images"}``."""
    n = data.n_frames if frames is None else min(frames, data.n_frames)
    field.eval()
    ps, ss, images = [], [], []
    with Stopwatch() as sw:
        for j in range(n):
            image, _ = render_frame(field, data, j, static)
            target = frame_target(data, j).to(image.device)
            ps.append(psnr(image, target))
            ss.append(ssim(image, target))
            images.append(image.cpu())
    field.train()
    return {"psnr": float(np.mean(ps)), "ssim": float(np.mean(ss)), "frames": n,
            "seconds": sw.seconds, "images": images, "psnr_frames": ps}


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


@dataclass
class AvatarResult:
    """What :func:`train_avatar` returns: config, evaluation history (instrument records),
    the field, the run folder and the prepared data (``train``, ``test``)."""

    config: AvatarConfig
    history: list[dict]
    field: AvatarField
    run_dir: Path | None
    data: dict = dataclasses.field(repr=False, default_factory=dict)
    train_seconds: float = 0.0

    @property
    def final(self) -> dict:
        return self.history[-1] if self.history else {}

    def report(self) -> Report:
        return Report("avatar-train", list(self.history))


def learning_rate(config: AvatarConfig, step: int) -> float:
    r""":math:`\eta_s = \eta_0(\eta_f/\eta_0)^{s/S}`."""
    return config.lr * (config.lr_final / config.lr) ** (min(step, config.steps) / config.steps)


def _to_uint8(image: torch.Tensor) -> np.ndarray:
    return (image.detach().cpu().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)


def side_by_side(truth: torch.Tensor, pred: torch.Tensor, gain: float = 4.0) -> torch.Tensor:
    """ground truth | prediction | error (|difference| × gain, grey) side by side."""
    err = ((pred - truth).abs().mean(-1, keepdim=True) * gain).clamp(0, 1).expand_as(pred)
    return torch.cat([truth, pred, err], dim=1)


def train_avatar(config: AvatarConfig, *, out: str | Path | None = None, resume: bool = False,
                 data: dict | None = None, show_progress: bool = True, log=None,
                 until: int | None = None) -> AvatarResult:
    """Train ``config`` (see the module docstring) and return an :class:`AvatarResult`.

    out: run folder (None keeps nothing on disk); resume: continue from its newest checkpoint
    (bit-identical on the CPU); data: ``{"train", "test"}`` prepared splits to reuse (as
    returned in ``result.data``); log: called with one line per evaluation; until: stop after
    this step as if interrupted.
    """
    run_dir = None if out is None else Path(out)
    ckpt = prepare_run_dir(config, run_dir, resume, resumable=RESUMABLE, error=AvatarError)
    device = resolve_device(config.device)
    # a damaged or foreign checkpoint stops here, before the (slow) sample preparation
    state = None if ckpt is None else read_checkpoint(ckpt, config, resumable=RESUMABLE,
                                                      device=device)
    static = config.model == "static"
    splits = load_avatar_data(config, show_progress)
    if data is None:
        n_train = len(splits["train"]) if config.train_frames is None else min(
            config.train_frames, len(splits["train"]))
        data = {"train": prepare_split(splits["train"], n_samples=config.n_samples,
                                       threshold=config.threshold, frames=list(range(n_train)),
                                       workers=config.workers, show_progress=show_progress),
                "test": prepare_split(splits["test"], n_samples=config.n_samples,
                                      threshold=config.threshold, workers=config.workers,
                                      show_progress=show_progress)}
    train_data, test_data = data["train"].to(device), data["test"].to(device)

    torch.manual_seed(config.seed)
    field = build_field(config, splits["train"]).to(device)
    optimizer = torch.optim.Adam(field.param_groups(config.lr), lr=config.lr,
                                 betas=(0.9, 0.99), eps=1e-15,
                                 fused=device.type in ("cpu", "cuda"))
    generator = torch.Generator(device=device).manual_seed(config.seed)
    start, train_seconds, history = 0, 0.0, []
    if state is not None:
        restore(state, ckpt, {"field": field}, optimizer, generator)
        start, train_seconds = int(state["step"]), float(state["train_seconds"])
        path = run_dir / "metrics.json"
        history = [r for r in (Report.from_json(path).records if path.is_file() else [])
                   if r.get("step", 0) <= start]

    n_rays = len(train_data.ray_count)
    h, w = train_data.images.shape[1:3]
    colors = train_data.images.reshape(-1, 3)
    alphas = train_data.alpha.reshape(-1)
    pixel_global = train_data.ray_frame * (h * w) + train_data.ray_pixel

    def one_step(batch_rays: int):
        # sample rays (only rays that reach the mesh band: the others are background)
        rays = torch.randint(n_rays, (batch_rays,), generator=generator, device=device)
        pts, dirs, local, deltas, t, expr = _gather(
            train_data, rays, static, generator if config.jitter else None)
        if config.random_background:
            bg = torch.rand(len(rays), 3, generator=generator, device=device)
        else:
            bg = torch.ones(len(rays), 3, device=device)
        a = alphas[pixel_global[rays]][:, None]
        target = colors[pixel_global[rays]] * a + bg * (1 - a)
        # query the field at the kept canonical samples + composite
        out = render_samples(field, pts, dirs, local, deltas, t, len(rays), expr, bg)
        # loss: Huber photometric + mask
        loss = F.huber_loss(out.rgb, target, delta=config.huber_delta) + \
            config.mask_weight * torch.mean((out.opacity - a[:, 0]) ** 2)
        # step, unless the loss or a gradient is not finite
        return len(local), loss.item(), take_step(loss, optimizer)

    checkpoints = None if run_dir is None else run_dir / "checkpoints"
    guard = StepGuard(config.batch_rays, checkpoints=checkpoints, error=AvatarError, log=log,
                      lr=config.lr)
    with lock_run_dir(run_dir, AvatarError, new_run=not resume):
        if run_dir is not None and not resume:
            checkpoints.mkdir(parents=True, exist_ok=True)
            config.to_json(run_dir / "config.json")
        samples_since, seconds_since = 0, 0.0
        bar = progress(range(start + 1, config.steps + 1), desc=config.method,
                       disable=not show_progress, initial=start, total=config.steps)
        for step in bar:
            if until is not None and step > until:
                break
            with Stopwatch() as sw:
                for group in optimizer.param_groups:
                    group["lr"] = learning_rate(config, step)
                # one step; out of memory: the guard halves the batch and tries again
                n_samples, loss_value, skipped = guard.run(step, one_step)
            guard.skipped(step, skipped)  # NaN / inf: no update; several in a row: stop
            train_seconds += sw.seconds
            seconds_since += sw.seconds
            samples_since += n_samples
            if step % config.eval_every == 0 or step == config.steps:
                final = step == config.steps
                ev = evaluate_avatar(field, test_data, static,
                                     frames=None if final or not config.eval_frames
                                     else config.eval_frames)
                rec = record(config.method, seconds=train_seconds, psnr=ev["psnr"],
                             ssim=ev["ssim"], step=step,
                             loss=loss_value if math.isfinite(loss_value) else None,
                             split="test", frames=ev["frames"], samples=n_samples,
                             samples_per_second=samples_since / max(seconds_since, 1e-12),
                             eval_seconds=ev["seconds"], batch_rays=guard.batch_rays,
                             skipped_steps=guard.skipped_steps,
                             dropped_fraction=data["train"].stats["dropped"],
                             prepare_seconds=data["train"].stats["seconds"])
                history.append(rec)
                samples_since, seconds_since = 0, 0.0
                bar.set_postfix(psnr=f"{ev['psnr']:.2f}")
                if log is not None:
                    log(f"step {step:6d}  {train_seconds:7.1f} s  test PSNR {ev['psnr']:6.2f} "
                        f"dB  SSIM {ev['ssim']:.3f}  {rec['samples_per_second']:.3g} samples/s")
                if run_dir is not None:
                    write_png(run_dir / "renders" / f"step_{step:07d}.png",
                              side_by_side(frame_target(test_data, 0).cpu(), ev["images"][0]))
            if run_dir is not None and (step % config.checkpoint_every == 0
                                        or step == config.steps):
                save_checkpoint(checkpoints, step, snapshot({"field": field}, optimizer,
                                                            generator, train_seconds, config),
                                keep=config.keep_checkpoints)
                Report("avatar-train", history).to_json(run_dir / "metrics.json")
        bar.close()
        if run_dir is not None:
            Report("avatar-train", history).to_json(run_dir / "metrics.json")
    return AvatarResult(config, history, field, run_dir, data, train_seconds)


# --------------------------------------------------------------------------------------------
# Runs on disk: evaluate, render, reenact
# --------------------------------------------------------------------------------------------


def load_avatar_run(run_dir: str | Path, device: str = "auto"):
    """``(config, field, splits, state)`` of a run folder, from its newest checkpoint."""
    dev = resolve_device(device)
    config, ckpt, state = open_run(run_dir, AvatarConfig, resumable=RESUMABLE,
                                   error=AvatarError, device=dev)
    splits = load_avatar_data(config, show_progress=False)
    field = build_field(config, splits["train"])
    restore(state, ckpt, {"field": field})
    return config, field.to(dev).eval(), splits, state


def evaluate_avatar_run(run_dir: str | Path, device: str = "auto",
                        show_progress: bool = True) -> dict:
    """PSNR / SSIM of a run's newest checkpoint on every test frame; the record is appended
    to ``RUN/metrics.json`` and returned."""
    run_dir = Path(run_dir)
    config, field, splits, state = load_avatar_run(run_dir, device)
    test = prepare_split(splits["test"], n_samples=config.n_samples, threshold=config.threshold,
                         workers=config.workers, show_progress=show_progress)
    ev = evaluate_avatar(field, test.to(resolve_device(device)), config.model == "static")
    rec = record(config.method, seconds=float(state["train_seconds"]), psnr=ev["psnr"],
                 ssim=ev["ssim"], step=int(state["step"]), split="test", frames=ev["frames"],
                 eval_seconds=ev["seconds"], dropped_fraction=test.stats["dropped"],
                 evaluation="eval")
    path = run_dir / "metrics.json"
    history = Report.from_json(path).records if path.is_file() else []
    Report("avatar-train", history + [rec]).to_json(path)
    return rec


def render_avatar_run(run_dir: str | Path, *, reenact: str | Path | None = None,
                      out: str | Path | None = None, device: str = "auto",
                      show_progress: bool = True, fps: int = 10) -> list[Path]:
    """Ground truth | prediction | error side by side for every test frame, as PNGs and an
    animated GIF (imageio), in ``out`` (default ``RUN/renders/test``).

    ``reenact``: an INSTA folder with another expression-and-pose sequence (tracked meshes,
    expression coefficients, images if any), e.g. written by
    :func:`nerf_edu.avatar.scene.make_head_scene` with another seed: the avatar is driven by
    its meshes and expressions (all its frames, in order), default ``RUN/renders/reenact``."""
    import imageio.v3 as iio

    run_dir = Path(run_dir)
    config, field, splits, _ = load_avatar_run(run_dir, device)
    if reenact is None:
        split, name = splits["test"], "test"
    else:
        split, name = _reenact_split(Path(reenact), splits["train"]), "reenact"
    folder = Path(out) if out is not None else run_dir / "renders" / name
    data = prepare_split(split, n_samples=config.n_samples, threshold=config.threshold,
                         workers=config.workers, show_progress=show_progress)
    data = data.to(resolve_device(device))
    frames, paths = [], []
    for j in range(data.n_frames):
        image, _ = render_frame(field, data, j, config.model == "static")
        panel = side_by_side(frame_target(data, j).to(image.device), image)
        path = folder / f"{name}_{j:03d}.png"
        write_png(path, panel)
        paths.append(path)
        frames.append(_to_uint8(panel))
    gif = folder / f"{name}.gif"
    tmp = gif.with_name(f".{gif.name}.tmp")
    iio.imwrite(tmp, np.stack(frames), duration=1000 / fps, loop=0, extension=".gif")
    os.replace(tmp, gif)
    paths.append(gif)
    return paths


def _reenact_split(root: Path, train: InstaSplit) -> InstaSplit:
    """All frames of the INSTA folder ``root`` (train, val and test, in frame order); its
    meshes must have the avatar's topology."""
    parts = [load_insta(root, s, load_seg=False, load_depth=False) for s in ("train", "val",
                                                                             "test")]
    if parts[0].triangles.shape != train.triangles.shape or not np.array_equal(
            parts[0].triangles, train.triangles):
        raise AvatarError(f"{root}: its meshes do not share the avatar's topology "
                          f"({len(parts[0].triangles)} vs {len(train.triangles)} triangles); "
                          "reenact with a sequence of the same head model")
    # every frame once, in frame order (a val split may repeat test frames)
    ids = np.concatenate([p.frame_ids for p in parts])
    _, order = np.unique(ids, return_index=True)

    def cat(name):
        return np.concatenate([getattr(p, name) for p in parts])[order]

    return dataclasses.replace(parts[0], split="reenact", c2w=cat("c2w"), images=cat("images"),
                               alpha=cat("alpha"), vertices=cat("vertices"),
                               expressions=cat("expressions"), depth=None, seg=None,
                               frame_ids=cat("frame_ids"), canonical=train.canonical)


def summary(result: AvatarResult) -> dict[str, Any]:
    """The numbers the CLI prints at the end of a run."""
    return {"psnr": result.final.get("psnr"), "ssim": result.final.get("ssim"),
            "seconds": result.train_seconds, "dropped": result.data["train"].stats["dropped"]}


def is_insta_folder(path: str | Path) -> bool:
    """True when ``path`` looks like an INSTA folder (``transforms_train.json`` beside
    ``canonical.obj``, or frames with a ``mesh_path``): what `nerf-edu train --data DIR` uses to
    pick the avatar trainer."""
    p = Path(path)
    if not (p / "transforms_train.json").is_file():
        return False
    if (p / "canonical.obj").is_file():
        return True
    try:  # canonical.obj missing: the frames still say INSTA (load_insta then names the file)
        frames = json.loads((p / "transforms_train.json").read_text()).get("frames")
        return isinstance(frames, list) and bool(frames) and "mesh_path" in frames[0]
    except (OSError, ValueError, AttributeError, TypeError):
        return False


def main_job(options: dict | None = None, *, out: str | Path | None = None,
             resume: bool = False, log=print, show_progress: bool = True) -> AvatarResult:
    """`nerf-edu train` for avatars: build the :class:`AvatarConfig` from ``options`` (the
    given command-line options, on top of ``RUN/config.json`` when resuming), train, then
    write the test-frame renders (PNGs + GIF) into ``RUN/renders/test``. ``out`` defaults to
    ``runs/avatar`` (built-in head) or ``runs/NAME`` (``options["data"]``)."""
    options = dict(options or {})
    if options.get("data") is not None:
        options["data"] = str(Path(options["data"]).resolve())
    run = Path(out) if out is not None else Path("runs") / (
        Path(options["data"]).name if options.get("data") else "avatar")
    base = {}
    if resume and (run / "config.json").is_file():
        base = read_run_config(AvatarConfig, run, AvatarError).to_dict()
    config = AvatarConfig.from_dict({**base, **options})
    log(f"AvatarConfig({', '.join(f'{k}={v!r}' for k, v in config.to_dict().items())})")
    result = train_avatar(config, out=run, resume=resume, log=log, show_progress=show_progress)
    paths = render_avatar_run(run, device=config.device, show_progress=show_progress)
    final = result.final
    if final:
        log(f"{run}: step {final['step']}, test PSNR {final['psnr']:.2f} dB, SSIM "
            f"{final['ssim']:.3f} over {final['frames']} test frames, "
            f"{result.train_seconds:.1f} s of training "
            f"({result.data['train'].stats['dropped']:.1%} of samples dropped by the mesh "
            f"distance); renders in {paths[-1].parent}")
    return result


def is_avatar_run(run_dir: str | Path) -> bool:
    """True when ``RUN/config.json`` is an :class:`AvatarConfig` (what `nerf-edu eval` and
    `nerf-edu render` use to pick the avatar functions)."""
    path = Path(run_dir) / "config.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and data.get("model") in AVATAR_MODELS and "threshold" in data
