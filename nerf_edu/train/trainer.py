"""The trainer: fit a radiance field to the images of a dataset, evaluate held-out views, keep a
run folder.

A run is a :class:`Training`: one step of it (:meth:`Training.batch_step`) reads top to
bottom — sample rays → query field → composite → loss → step — and :meth:`Training.steps`
yields after each one, so :func:`train` and the benchmarks drive the same steps. Everything
around it (data, models, checkpoints, evaluation) is a small function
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

from nerf_edu.instrument import Stopwatch, record
from nerf_edu.run.device import resolve_device
from nerf_edu.run.loop import Step, StepRun
from nerf_edu.run.metrics import psnr, ssim
from nerf_edu.run.result import RunError, RunResult
from nerf_edu.run.runs import (
    StepGuard,
    open_run,
    prepare_run_dir,
    read_checkpoint,
    read_metrics,
    restore,
    take_step,
    write_metrics,
    write_png,
)
from nerf_edu.run.schedule import learning_rate
from nerf_edu.train.config import TrainConfig
from nerf_edu.train.models import check_model, model_spec, skipped_fraction
from nerf_edu.train.rendering import ray_bounds

__all__ = [
    "Step",
    "TrainError",
    "TrainResult",
    "Training",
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


class TrainError(RunError):
    """A run cannot start or continue as asked; the message says what to change."""


@dataclass
class TrainResult(RunResult):
    """What :func:`train` returns: a :class:`~nerf_edu.run.result.RunResult` (config,
    evaluation history — records with step, seconds, cpu_seconds, psnr, ssim,
    samples_per_second —, run folder, training seconds) plus the trained ``fields`` and the
    ``dataset``."""

    fields: dict = field(default_factory=dict)
    dataset: object = field(repr=False, default=None)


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


# --------------------------------------------------------------------------------------------
# The loop, a step at a time
# --------------------------------------------------------------------------------------------


class Training(StepRun):
    """One run of :func:`train`, a step at a time.

    Making one checks the model, prepares the run folder (``resume``: reads its newest
    checkpoint), loads the data and builds the model; nothing is written yet.
    :meth:`~nerf_edu.run.loop.StepRun.steps` then trains, yielding a
    :class:`~nerf_edu.run.loop.Step` after each step; :meth:`result` is the run so far.
    :func:`train` runs every step; the benchmarks (Chapter 6's Fig. 2, Chapter 5's grids
    against an MLP, ``bench skip``) drive several runs one step each in turn, so their figures
    come from this code with the CLI's settings.

    >>> run = Training(TrainConfig(scene_size=16, steps=3, eval_every=3, batch_rays=16,
    ...                            n_coarse=4, n_fine=0, width=8, depth=1, eval_views=1))
    >>> [(s.step, s.evaluation is not None) for s in run.steps()]
    [(1, False), (2, False), (3, True)]
    >>> run.result().final["step"], run.finished
    (3, True)
    """

    error = TrainError

    def __init__(self, config: TrainConfig, *, out: str | Path | None = None,
                 resume: bool = False, dataset=None, log=None,
                 until: int | None = None) -> None:
        self.config, self.log, self.until, self.resume = config, log, until, resume
        self.run_dir = None if out is None else Path(out)
        try:  # a field config the field rejects: before anything is loaded or written
            check_model(config)
        except ValueError as err:
            raise TrainError(str(err)) from None
        ckpt = prepare_run_dir(config, self.run_dir, resume, resumable=RESUMABLE,
                               error=TrainError)
        self.device = device = resolve_device(config.device)
        # a damaged or foreign checkpoint stops here, before anything is loaded or written
        state = None if ckpt is None else read_checkpoint(ckpt, config, resumable=RESUMABLE,
                                                          device=device)
        self.data = data = dataset if dataset is not None else load_dataset(config)
        self.spec = model_spec(config.model)
        torch.manual_seed(config.seed)
        self.fields = {k: (f.to(device) if f is not None else None)
                       for k, f in build_fields(config, data.aabb, data.aabb_scale).items()}
        self.optimizer = self.spec.optimizer(config, self.fields)
        self.generator = torch.Generator(device=device).manual_seed(config.seed)
        # step done; seconds of the steps (wall, CPU); what max_seconds counts: training steps
        # and periodic evaluations
        self.step_count, self.train_seconds, self.cpu_seconds, self.elapsed = 0, 0.0, 0.0, 0.0
        self.history: list[dict] = []
        # a budget of field evaluations per step sizes the batch (0: a fixed batch_rays)
        self.budget = config.samples_budget(data.aabb_scale)
        batch_rays = config.batch_rays
        if state is not None:
            restore(state, ckpt, self.fields, self.optimizer, self.generator)
            self.step_count, self.train_seconds = int(state["step"]), float(state["train_seconds"])
            self.elapsed = float(state.get("elapsed_seconds", self.train_seconds))
            self.cpu_seconds = float(state.get("cpu_seconds", 0.0))
            if self.budget:
                batch_rays = int(state.get("batch_rays", batch_rays))
            self.history = read_metrics(self.run_dir, until_step=self.step_count)
        self.aabb, self.background = data.aabb.to(device), data.background.to(device)
        self.origins, self.directions, self.colors = (x.to(device)
                                                      for x in data.train.all_rays())
        self.near, self.far = ray_bounds(self.origins, self.directions, self.aabb,
                                         config.near_min)
        self.alphas = _random_background_alphas(config, data, device)
        self.checkpoints = None if self.run_dir is None else self.run_dir / "checkpoints"
        self.guard = StepGuard(batch_rays, checkpoints=self.checkpoints, error=TrainError,
                               log=log, lr=config.lr)
        self._since = dict.fromkeys(_SINCE, 0)  # what the next evaluation record averages

    def batch_step(self, n_rays: int) -> tuple:
        """The algorithm of one step on ``n_rays`` rays: ``(BatchRender, loss, skipped)``."""
        g = self.generator
        # sample rays (and, on random backgrounds, a colour per ray)
        idx = torch.randint(self.origins.shape[0], (n_rays,), generator=g, device=self.device)
        target, bg = _targets(self.colors, idx, self.background, self.alphas, g)
        # query field + composite (nerf: coarse, then fine from the coarse weights;
        # ngp / voxel: march occupied cells, terminate early, composite packed samples)
        batch = self.spec.render_batch(self.config, self.fields, self.origins[idx],
                                       self.directions[idx], self.near[idx], self.far[idx],
                                       background=bg, generator=g)
        # loss: photometric error of every render (NeRF eq. 6: coarse + fine)
        loss = torch.mean((batch.predictions[0] - target) ** 2)
        for rgb in batch.predictions[1:]:
            loss = loss + torch.mean((rgb - target) ** 2)
        # step, unless the loss or a gradient is not finite
        return batch, loss.item(), take_step(loss, self.optimizer)

    @property
    def finished(self) -> bool:
        """The planned steps are done, or the time budget (``max_seconds``) is spent."""
        c = self.config
        return self.step_count >= c.steps or (c.max_seconds is not None
                                              and self.elapsed >= c.max_seconds)

    def step(self) -> Step:
        """Take the next step — learning rate, the model's bookkeeping, one batch — then, when
        due, evaluate and save a checkpoint."""
        config, step = self.config, self.step_count + 1
        with Stopwatch() as sw:
            for group in self.optimizer.param_groups:
                group["lr"] = learning_rate(config, step, self.elapsed)
            # the model's own bookkeeping (grid models: refresh the occupancy grid)
            self.spec.before_step(config, self.fields, step, self.generator)
            # one step; out of memory: the guard halves the batch and tries again
            batch, loss, skipped = self.guard.run(step, self.batch_step)
        self.guard.skipped(step, skipped)  # NaN / inf: no update; several in a row: stop
        rays = self.guard.batch_rays
        if self.budget:  # the next batch: as many rays as the budget buys at this step's rate
            self.guard.batch_rays = min(self.guard.cap,
                                        next_batch_rays(self.budget, batch.samples, rays))
        self.step_count = step
        self.train_seconds += sw.seconds
        self.cpu_seconds += sw.cpu_seconds
        self.elapsed += sw.seconds
        for key, value in zip(_SINCE, (batch.samples, sw.seconds, batch.samples_evaluated,
                                       batch.samples_dense, rays), strict=True):
            self._since[key] += value
        last = self.finished
        evaluation = None
        if step % config.eval_every == 0 or last:
            evaluation = self._evaluate(last, loss, batch.samples)
            if not last and self.finished:  # that evaluation spent the rest of max_seconds:
                last = True  # the run ends here, with its full-size evaluation
                evaluation = self._evaluate(last, loss, batch.samples)
        if self.run_dir is not None and (step % config.checkpoint_every == 0 or last):
            self.save(self.fields, self.optimizer, self.generator, self.train_seconds,
                      elapsed_seconds=self.elapsed, cpu_seconds=self.cpu_seconds,
                      batch_rays=self.guard.batch_rays)
        return Step(step, loss, rays, batch.samples, sw.seconds, evaluation, last)

    def _evaluate(self, last: bool, loss: float, samples: int) -> dict:
        """Held-out views (periodic evaluations at a pixel stride, the last at full size): one
        metrics record, one log line, a render."""
        config, since = self.config, self._since
        ev = evaluate(self.fields, self.data.val, self.aabb, config, views=config.eval_views,
                      background=self.background, device=self.device,
                      max_pixels=None if last else config.eval_pixels)
        self.elapsed += ev["seconds"]
        rec = record(config.method, seconds=self.train_seconds, cpu_seconds=self.cpu_seconds,
                     psnr=ev["psnr"], ssim=ev["ssim"], step=self.step_count,
                     loss=loss if math.isfinite(loss) else None, split="val",
                     views=ev["views"], samples=samples,
                     samples_per_ray=since["samples"] / max(since["rays"], 1),
                     samples_per_second=since["samples"] / max(since["seconds"], 1e-12),
                     eval_seconds=ev["seconds"], eval_stride=ev["stride"],
                     elapsed_seconds=self.elapsed, batch_rays=self.guard.batch_rays,
                     skipped_steps=self.guard.skipped_steps,
                     skipped_fraction=skipped_fraction(since["evaluated"], since["dense"]),
                     **self.spec.log_stats(config, self.fields))
        self.history.append(rec)
        self._since = dict.fromkeys(_SINCE, 0)
        if self.log is not None:
            self.log(f"step {self.step_count:6d}  {self.train_seconds:7.1f} s  val PSNR "
                     f"{ev['psnr']:6.2f} dB  SSIM {ev['ssim']:.3f}  "
                     f"{rec['samples_per_second']:.3g} samples/s")
        if self.run_dir is not None:
            s = ev["stride"]
            write_png(self.run_dir / "renders" / f"step_{self.step_count:07d}.png",
                      torch.cat([ev["images"][0], self.data.val.images[0][::s, ::s]], dim=1))
        return rec

    def result(self) -> TrainResult:
        """The run so far."""
        return TrainResult(self.config, self.history, self.run_dir, self.train_seconds,
                           fields=self.fields, dataset=self.data)


#: What an evaluation record averages over the steps since the previous one.
_SINCE = ("samples", "seconds", "evaluated", "dense", "rays")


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
    """Train ``config`` (every step of a :class:`Training`) and return a :class:`TrainResult`.

    out: run folder (config.json, metrics.json, checkpoints/, renders/); None keeps nothing
    on disk. resume: continue from the newest checkpoint in ``out`` (bit-identical on CPU).
    dataset: an already loaded :class:`nerf_edu.data.Dataset` (else from ``config``).
    log: called with one line per evaluation (default: silent).
    until: stop after this step as if interrupted (the schedule still follows config.steps);
    a later call with ``resume=True`` continues.
    """
    run = Training(config, out=out, resume=resume, dataset=dataset, log=log, until=until)
    for _ in run.steps(show_progress):
        pass
    return run.result()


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
    history = [r for r in read_metrics(run_dir)
               if not (r.get("split") == split and r.get("step") == rec["step"])]
    write_metrics(run_dir, "train", history + [rec])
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

