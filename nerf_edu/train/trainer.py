"""The trainer: fit a radiance field to the images of a dataset, evaluate held-out views, keep a
run folder.

The loop in :func:`train` reads top to bottom — sample rays → query field → composite → loss →
step → log — and everything around it (data, models, checkpoints, evaluation) is a small function
of its own. What differs between ``--model nerf``, ``ngp`` and ``voxel`` (the fields, the
optimiser, the occupancy-grid update, how a batch of rays is rendered) is the model's
:class:`~nerf_edu.train.models.ModelSpec`, looked up once in
:data:`~nerf_edu.train.models.REGISTRY`. A run folder holds::

    config.json      the TrainConfig (JSON round trip)
    metrics.json     one record per evaluation (nerf_edu.instrument.Report format)
    checkpoints/     step_XXXXXXX.pt, atomic, torch.load(weights_only=True)
    renders/         held-out views (PNG) at each evaluation; `nerf-edu render` adds more

Runs are deterministic on the CPU for a given seed: every random draw (batches, stratified
jitter, inverse-CDF samples, occupancy-grid cells) comes from one ``torch.Generator`` whose state
is checkpointed with every entry of the model's ``fields`` (the occupancy grid's buffers
included), so ``resume`` continues bit for bit — also after a SIGKILL. On CUDA a few kernels
add with atomics and runs agree only within the noise of the seed (see
:mod:`nerf_edu.run.runs`, which also holds the checks for damaged or foreign checkpoints, the
NaN and out-of-memory handling of a step, and the run-folder lock).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from nerf_edu.instrument import Report, Stopwatch, progress, record
from nerf_edu.run.checkpoint import save_checkpoint
from nerf_edu.run.device import resolve_device
from nerf_edu.run.metrics import psnr, ssim
from nerf_edu.run.runs import (
    StepGuard,
    lock_run_dir,
    open_run,
    prepare_run_dir,
    read_checkpoint,
    restore,
    snapshot,
    take_step,
    write_png,
)
from nerf_edu.run.schedule import learning_rate
from nerf_edu.train.config import TrainConfig
from nerf_edu.train.models import check_model, model_spec, skipped_fraction
from nerf_edu.train.rendering import ray_bounds

__all__ = [
    "TrainError",
    "TrainResult",
    "build_fields",
    "evaluate",
    "evaluate_run",
    "load_dataset",
    "load_run",
    "render_run",
    "resolve_device",
    "train",
]

#: Options that may change when a run is resumed: bookkeeping, and the optimisation's batch
#: and learning rate (what a NaN or out-of-memory stop asks to lower); not the model.
RESUMABLE = {"steps", "device", "eval_every", "checkpoint_every", "keep_checkpoints",
             "chunk_rays", "strict", "lr", "batch_rays", "batch_samples", "max_seconds",
             "eval_pixels", "eval_views"}

#: Rays per step between these bounds when a samples budget sizes the batch.
BUDGET_RAYS = (16, 2**16)


class TrainError(ValueError):
    """A run cannot start or continue as asked; the message says what to change."""


@dataclass
class TrainResult:
    """What :func:`train` returns: the config, the evaluation history (instrument records with
    step, seconds, psnr, ssim, samples_per_second), the trained fields and the run folder."""

    config: TrainConfig
    history: list[dict]
    fields: dict
    run_dir: Path | None
    dataset: object = field(repr=False, default=None)
    train_seconds: float = 0.0

    @property
    def final(self) -> dict:
        return self.history[-1] if self.history else {}

    def report(self) -> Report:
        return Report("train", list(self.history))


# --------------------------------------------------------------------------------------------
# Pieces
# --------------------------------------------------------------------------------------------


def load_dataset(config: TrainConfig):
    """The config's dataset: ``config.data`` (a transforms.json folder) or the built-in scene."""
    from nerf_edu.data import ensure_scene, load_transforms

    root = config.data if config.data is not None else ensure_scene(config.scene,
                                                                     config.scene_size)
    return load_transforms(root, downscale=config.downscale, background=config.background,
                           strict=config.strict, allow_outside=config.allow_outside_paths)


def build_fields(config: TrainConfig, aabb: torch.Tensor, aabb_scale: float = 1.0) -> dict:
    """The model's modules: NeRF's two networks ``coarse`` and ``fine`` (``None`` when
    ``n_fine == 0``), or a grid model's ``field`` and occupancy ``grid`` (cascades from
    ``aabb_scale``). A field config the field rejects is a :class:`TrainError`."""
    try:
        return model_spec(config.model).build(config, aabb, aabb_scale)
    except ValueError as err:
        raise TrainError(f"field: {err}") from None


def next_batch_rays(budget: int, samples: int, rays: int) -> int:
    """Rays of the next step under a budget of ``budget`` field evaluations, from the last
    step's ``samples`` over its ``rays`` (within :data:`BUDGET_RAYS`)."""
    per_ray = samples / max(rays, 1)
    want = BUDGET_RAYS[1] if per_ray <= 0 else int(budget / per_ray)
    return max(BUDGET_RAYS[0], min(BUDGET_RAYS[1], want))


def pixel_stride(height: int, width: int, max_pixels: int | None) -> int:
    """The smallest stride s with ⌈H/s⌉·⌈W/s⌉ <= ``max_pixels`` (1 when None)."""
    s = 1
    while max_pixels is not None and math.ceil(height / s) * math.ceil(width / s) > max_pixels:
        s += 1
    return s


@torch.no_grad()
def evaluate(
    fields: dict, image_set, aabb: torch.Tensor, config: TrainConfig, *,
    views: int | None = None, background: torch.Tensor | None = None,
    device: torch.device | str = "cpu", max_pixels: int | None = None,
) -> dict:
    """Render the first ``views`` images of ``image_set`` (all when None) deterministically and
    compare with the ground truth: ``{"psnr", "ssim", "mse", "views", "seconds", "images",
    "samples", "skipped_fraction", "stride"}`` (mean PSNR and SSIM over the views; ``images``
    the rendered (H, W, 3) tensors; ``samples`` field evaluations per view). ``max_pixels``:
    render every s-th pixel of every s-th row, s the smallest stride that keeps at most that
    many (:func:`pixel_stride`; the periodic evaluations during training), and compare with
    the same pixels of the ground truth."""
    device = torch.device(device)
    spec = model_spec(config.model)
    n = len(image_set) if views is None else min(views, len(image_set))
    psnrs, ssims, mses, images = [], [], [], []
    samples = evaluated = dense = 0
    bg = None if background is None else background.to(device)
    stride = 1
    with Stopwatch() as sw:
        for i in range(n):
            origins, directions = image_set.rays(i)
            target = image_set.images[i]
            stride = pixel_stride(*target.shape[:2], max_pixels)
            if stride > 1:
                origins, directions = origins[::stride, ::stride], directions[::stride, ::stride]
                target = target[::stride, ::stride]
            out = spec.render_image(config, fields, origins.to(device), directions.to(device),
                                    aabb.to(device), background=bg)
            samples += out["samples"]
            evaluated += out["samples_evaluated"]
            dense += out["samples_dense"]
            rgb = out["rgb"].cpu()
            images.append(rgb)
            psnrs.append(psnr(rgb, target))
            ssims.append(ssim(rgb, target))
            mses.append(torch.mean((rgb.double() - target.double()) ** 2).item())
    return {"psnr": float(np.mean(psnrs)), "ssim": float(np.mean(ssims)),
            "mse": float(np.mean(mses)), "views": n, "seconds": sw.seconds, "images": images,
            "samples": samples / max(n, 1), "stride": stride,
            "skipped_fraction": skipped_fraction(evaluated, dense)}


def _random_background_alphas(config: TrainConfig, data, device) -> torch.Tensor | None:
    """The training pixels' alphas (N·H·W,) when the run trains on random backgrounds, else
    None. ``random_background`` None means: on for the grid models when the images have an
    alpha channel (instant-ngp's choice: a fixed background lets a field paint empty space in
    the background colour, which the occupancy grid then cannot skip), off for nerf."""
    use = config.random_background
    if use is None:
        use = config.model != "nerf" and data.train.alphas is not None
    if use and data.train.alphas is None:
        raise TrainError("random_background: the training images have no alpha channel; "
                         "drop --random-background")
    return data.train.alphas.reshape(-1).to(device) if use else None


def _targets(colors: torch.Tensor, idx: torch.Tensor, background: torch.Tensor,
             alphas: torch.Tensor | None, generator: torch.Generator):
    r"""Target colours of the batch and the background to render it with: the dataset's, or
    with ``alphas`` a random colour :math:`\mathbf b` per ray and the pixel re-composited on it,
    :math:`\mathbf c = \mathbf c_\text{white} + (1 - a)(\mathbf b - \mathbf c_\text{white bg})`."""
    if alphas is None:
        return colors[idx], background
    bg = torch.rand(idx.shape[0], 3, generator=generator, device=colors.device)
    return colors[idx] + (1 - alphas[idx])[:, None] * (bg - background), bg


def _write_metrics(run_dir: Path | None, history: list[dict]) -> None:
    if run_dir is not None:
        Report("train", history).to_json(run_dir / "metrics.json")


def _read_history(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.json"
    return Report.from_json(path).records if path.is_file() else []


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


def train(
    config: TrainConfig,
    *,
    out: str | Path | None = None,
    resume: bool = False,
    dataset=None,
    show_progress: bool = True,
    log=None,
    until: int | None = None,
) -> TrainResult:
    """Train ``config`` and return a :class:`TrainResult`.

    out: run folder (config.json, metrics.json, checkpoints/, renders/); None keeps nothing
    on disk. resume: continue from the newest checkpoint in ``out`` (bit-identical on CPU).
    dataset: an already loaded :class:`nerf_edu.data.Dataset` (else from ``config``).
    log: called with one line per evaluation (default: silent).
    until: stop after this step as if interrupted (the schedule still follows config.steps);
    a later call with ``resume=True`` continues.
    """
    run_dir = None if out is None else Path(out)
    try:  # a field config the field rejects: before anything is loaded or written
        check_model(config)
    except ValueError as err:
        raise TrainError(str(err)) from None
    ckpt = prepare_run_dir(config, run_dir, resume, resumable=RESUMABLE, error=TrainError)
    device = resolve_device(config.device)
    # a damaged or foreign checkpoint stops here, before anything is loaded or written
    state = None if ckpt is None else read_checkpoint(ckpt, config, resumable=RESUMABLE,
                                                      device=device)
    data = dataset if dataset is not None else load_dataset(config)
    spec = model_spec(config.model)
    torch.manual_seed(config.seed)
    fields = {k: (f.to(device) if f is not None else None)
              for k, f in build_fields(config, data.aabb, data.aabb_scale).items()}
    optimizer = spec.optimizer(config, fields)
    generator = torch.Generator(device=device).manual_seed(config.seed)
    start, train_seconds, history = 0, 0.0, []
    # what max_seconds counts: training steps and periodic evaluations
    elapsed = 0.0
    # a budget of field evaluations per step sizes the batch (0: a fixed batch_rays)
    budget = config.samples_budget(data.aabb_scale)
    batch_rays = config.batch_rays
    if state is not None:
        restore(state, ckpt, fields, optimizer, generator)
        start, train_seconds = int(state["step"]), float(state["train_seconds"])
        elapsed = float(state.get("elapsed_seconds", train_seconds))
        if budget:
            batch_rays = int(state.get("batch_rays", batch_rays))
        history = [r for r in _read_history(run_dir) if r.get("step", 0) <= start]
    aabb, background = data.aabb.to(device), data.background.to(device)
    origins, directions, colors = (x.to(device) for x in data.train.all_rays())
    near, far = ray_bounds(origins, directions, aabb, config.near_min)
    alphas = _random_background_alphas(config, data, device)

    def one_step(n_rays: int):
        # sample rays
        idx = torch.randint(origins.shape[0], (n_rays,), generator=generator, device=device)
        target, bg = _targets(colors, idx, background, alphas, generator)
        # query field + composite (nerf: coarse, then fine from the coarse weights;
        # ngp / voxel: march occupied cells, terminate early, composite packed samples)
        batch = spec.render_batch(config, fields, origins[idx], directions[idx], near[idx],
                                  far[idx], background=bg, generator=generator)
        # loss: photometric error of every render (NeRF eq. 6: coarse + fine)
        loss = torch.mean((batch.predictions[0] - target) ** 2)
        for rgb in batch.predictions[1:]:
            loss = loss + torch.mean((rgb - target) ** 2)
        # step, unless the loss or a gradient is not finite
        return batch, loss.item(), take_step(loss, optimizer)

    checkpoints = None if run_dir is None else run_dir / "checkpoints"
    guard = StepGuard(batch_rays, checkpoints=checkpoints, error=TrainError, log=log,
                      lr=config.lr)
    with lock_run_dir(run_dir, TrainError, new_run=not resume):
        if run_dir is not None and not resume:  # only once data and model built: no empty runs
            checkpoints.mkdir(parents=True, exist_ok=True)
            config.to_json(run_dir / "config.json")
        samples_since, seconds_since, evaluated_since, dense_since = 0, 0.0, 0, 0
        bar = progress(range(start + 1, config.steps + 1), desc=config.method,
                       disable=not show_progress, initial=start, total=config.steps)
        for step in bar:
            if until is not None and step > until or (config.max_seconds is not None
                                                      and elapsed >= config.max_seconds):
                break
            with Stopwatch() as sw:
                for group in optimizer.param_groups:
                    group["lr"] = learning_rate(config, step, elapsed)
                # the model's own bookkeeping (grid models: refresh the occupancy grid)
                spec.before_step(config, fields, step, generator)
                # one step; out of memory: the guard halves the batch and tries again
                batch, loss_value, skipped = guard.run(step, one_step)
            guard.skipped(step, skipped)  # NaN / inf: no update; several in a row: stop
            if budget:  # the next batch: as many rays as the budget buys at this step's rate
                guard.batch_rays = min(guard.cap, next_batch_rays(budget, batch.samples,
                                                                  guard.batch_rays))
            train_seconds += sw.seconds
            elapsed += sw.seconds
            seconds_since += sw.seconds
            samples_since += batch.samples
            evaluated_since += batch.samples_evaluated
            dense_since += batch.samples_dense
            # the last step: the planned count, or the time budget spent
            last = step == config.steps or (config.max_seconds is not None
                                            and elapsed >= config.max_seconds)

            # log: evaluate held-out views (periodic ones at a pixel stride, the last at full
            # size), write metrics, renders and a checkpoint
            if step % config.eval_every == 0 or last:
                ev = evaluate(fields, data.val, aabb, config, views=config.eval_views,
                              background=background, device=device,
                              max_pixels=None if last else config.eval_pixels)
                elapsed += ev["seconds"]
                rec = record(config.method, seconds=train_seconds, psnr=ev["psnr"],
                             ssim=ev["ssim"], step=step,
                             loss=loss_value if math.isfinite(loss_value) else None,
                             split="val", views=ev["views"], samples=batch.samples,
                             samples_per_second=samples_since / max(seconds_since, 1e-12),
                             eval_seconds=ev["seconds"], eval_stride=ev["stride"],
                             elapsed_seconds=elapsed, batch_rays=guard.batch_rays,
                             skipped_steps=guard.skipped_steps,
                             skipped_fraction=skipped_fraction(evaluated_since, dense_since),
                             **spec.log_stats(config, fields))
                history.append(rec)
                samples_since, seconds_since, evaluated_since, dense_since = 0, 0.0, 0, 0
                bar.set_postfix(psnr=f"{ev['psnr']:.2f}")
                if log is not None:
                    log(f"step {step:6d}  {train_seconds:7.1f} s  val PSNR {ev['psnr']:6.2f} dB"
                        f"  SSIM {ev['ssim']:.3f}  {rec['samples_per_second']:.3g} samples/s")
                if run_dir is not None:
                    write_png(run_dir / "renders" / f"step_{step:07d}.png",
                              torch.cat([ev["images"][0],
                                         data.val.images[0][::ev["stride"], ::ev["stride"]]],
                                        dim=1))
            if run_dir is not None and (step % config.checkpoint_every == 0 or last):
                save_checkpoint(checkpoints, step, snapshot(fields, optimizer, generator,
                                                            train_seconds, config,
                                                            elapsed_seconds=elapsed,
                                                            batch_rays=guard.batch_rays),
                                keep=config.keep_checkpoints)
                _write_metrics(run_dir, history)
            if last:
                break
        bar.close()
        _write_metrics(run_dir, history)
    return TrainResult(config, history, fields, run_dir, data, train_seconds)


# --------------------------------------------------------------------------------------------
# Runs on disk: evaluate and render
# --------------------------------------------------------------------------------------------


def load_run(run_dir: str | Path, device: str = "auto", dataset=None):
    """``(config, fields, dataset, state)`` of a run folder, from its newest checkpoint."""
    dev = resolve_device(device)
    config, ckpt, state = open_run(run_dir, TrainConfig, resumable=RESUMABLE, error=TrainError,
                                   device=dev)
    data = dataset if dataset is not None else load_dataset(config)
    fields = build_fields(config, data.aabb, data.aabb_scale)
    restore(state, ckpt, fields)
    for f in fields.values():
        if f is not None:
            f.to(dev).eval()
    return config, fields, data, state


def evaluate_run(run_dir: str | Path, split: str = "test", device: str = "auto",
                 dataset=None) -> dict:
    """Evaluate a run's newest checkpoint on every view of ``split``; the record is appended
    to ``RUN/metrics.json`` and returned."""
    run_dir = Path(run_dir)
    config, fields, data, state = load_run(run_dir, device, dataset)
    dev = resolve_device(device)
    ev = evaluate(fields, data.splits[split], data.aabb, config,
                  background=data.background, device=dev)
    rec = record(config.method, seconds=float(state["train_seconds"]), psnr=ev["psnr"],
                 ssim=ev["ssim"], step=int(state["step"]), split=split, views=ev["views"],
                 eval_seconds=ev["seconds"], skipped_fraction=ev["skipped_fraction"])
    history = [r for r in _read_history(run_dir)
               if not (r.get("split") == split and r.get("step") == rec["step"])]
    _write_metrics(run_dir, history + [rec])
    return rec


def render_run(run_dir: str | Path, split: str = "test", out: str | Path | None = None,
               device: str = "auto", dataset=None) -> list[Path]:
    """Render every view of ``split`` (held-out; for the built-in scenes the test views are a
    novel orbit) from the newest checkpoint to PNGs in ``out`` (default RUN/renders/SPLIT)."""
    run_dir = Path(run_dir)
    config, fields, data, state = load_run(run_dir, device, dataset)
    dev = resolve_device(device)
    folder = Path(out) if out is not None else run_dir / "renders" / split
    ev = evaluate(fields, data.splits[split], data.aabb, config,
                  background=data.background, device=dev)
    paths = []
    for i, image in enumerate(ev["images"]):
        path = folder / f"{split}_{i:03d}.png"
        write_png(path, image)
        paths.append(path)
    tmp = folder / ".views.json.tmp"
    tmp.write_text(json.dumps({"step": int(state["step"]), "psnr": ev["psnr"],
                               "ssim": ev["ssim"], "files": [str(p.name) for p in paths]},
                              indent=2) + "\n")
    os.replace(tmp, folder / "views.json")
    return paths

