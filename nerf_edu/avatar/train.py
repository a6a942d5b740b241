"""Training the head avatar (Chapter 7): `nerf-edu train` with no arguments.

The loop reads top to bottom, as INSTA trains: draw rays from a few random frames → march them
and skip the samples far from the frame's mesh → map the kept samples through their nearest
triangle into the canonical space → query the field → composite → loss → step → log. Nothing
is prepared for every frame before the first step; a frame's image, mesh, nearest-triangle
tree and voxel band are read and built when a step first draws it
(:class:`nerf_edu.avatar.frames.FrameStore`), so start-up does not grow with the sequence.

Loss (INSTA): Huber on the colour composited over a *random* background (so the field cannot
paint the background into the head) plus a mask term on the opacity,

.. math::
    \\mathcal L = \\mathrm{Huber}_\\delta\\bigl(\\hat C_r, \\alpha_r C_r + (1 - \\alpha_r)
    \\mathbf b_r\\bigr) + \\lambda_m\\,(\\hat O_r - \\alpha_r)^2,

with :math:`\\mathbf b_r \\sim U[0,1]^3` per ray. Adam as instant-ngp (β = (0.9, 0.99),
ε = 1e-15), learning rate decayed exponentially.

A run folder holds ``config.json`` (:class:`~nerf_edu.avatar.config.AvatarConfig`),
``metrics.json`` (one record per evaluation: step, seconds, PSNR, SSIM, samples/s, fraction of
samples skipped, seconds to the first step), ``checkpoints/`` (atomic,
:mod:`nerf_edu.run.checkpoint`) and ``renders/``.

>>> cfg = AvatarConfig(scene_size=24, scene_frames=8, scene_test=2, steps=4, eval_every=4,
...                    batch_rays=64, n_samples=12)
>>> result = train_avatar(cfg, show_progress=False)
>>> sorted(k for k in result.final if k in {"psnr", "ssim", "step"})
['psnr', 'ssim', 'step']
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
import torch.nn.functional as F

from nerf_edu.avatar.config import RESUMABLE, AvatarConfig, AvatarError
from nerf_edu.avatar.field import DEFAULT_AVATAR_CONFIG, AvatarField, mouth_region, render_samples
from nerf_edu.avatar.frames import FrameStore
from nerf_edu.avatar.insta import InstaFrames, open_insta
from nerf_edu.data.errors import DatasetError
from nerf_edu.instrument import Stopwatch, progress, record
from nerf_edu.run.device import resolve_device
from nerf_edu.run.loop import Step, StepRun
from nerf_edu.run.metrics import masked_psnr, psnr, ssim
from nerf_edu.run.result import RunResult
from nerf_edu.run.runs import (
    StepGuard,
    prepare_run_dir,
    read_checkpoint,
    read_metrics,
    restore,
    take_step,
    undo_new_run,
    write_png,
)
from nerf_edu.run.schedule import learning_rate

__all__ = [
    "AvatarData",
    "AvatarResult",
    "AvatarTraining",
    "FrameRenders",
    "build_field",
    "evaluate_avatar",
    "frame_mask",
    "frame_target",
    "learning_rate",
    "load_avatar_data",
    "render_frame",
    "side_by_side",
    "store_options",
    "train_avatar",
    "trivial_baselines",
]


# --------------------------------------------------------------------------------------------
# Data: the two splits, read frame by frame
# --------------------------------------------------------------------------------------------


@dataclass
class AvatarData:
    """The splits of a run: ``train`` and ``test`` :class:`~nerf_edu.avatar.frames.FrameStore`
    (frames read and geometry built on first use), ``root`` the INSTA folder, ``open_seconds``
    what opening took (transforms files, canonical mesh: the same for any number of frames)."""

    root: Path
    train: FrameStore
    test: FrameStore
    open_seconds: float = 0.0

    def __getitem__(self, split: str) -> FrameStore:  # data["train"], as before
        return {"train": self.train, "test": self.test}[split]

    def close(self) -> None:
        self.train.frames.close()
        self.test.frames.close()

    def matching(self, config: AvatarConfig, device: torch.device | str) -> AvatarData:
        """This data as ``config`` marches it (its model, samples, threshold, band, nearest
        index, device): the same frames, each read once, and the same trees and bands where
        they can be shared — so that the variants of one scene train on one read of it."""
        kw = store_options(config, device)
        train, test = self.train.with_options(**kw), self.test.with_options(
            **{**kw, "cache_mb": min(config.cache_mb, 256.0)})
        if train is self.train and test is self.test:
            return self
        return AvatarData(self.root, train, test, self.open_seconds)


def store_options(config: AvatarConfig, device: torch.device | str) -> dict:
    """The :class:`~nerf_edu.avatar.frames.FrameStore` options of ``config``."""
    return dict(device=torch.device(device), deform=config.model == "avatar",
                threshold=config.threshold, n_samples=config.n_samples, cell=config.band_cell,
                backend=config.nearest, occlusion=config.occlusion,
                deformation=config.deformation, cache_mb=float(config.cache_mb))


def open_splits(config: AvatarConfig) -> tuple[Path, InstaFrames, InstaFrames]:
    """The INSTA folder of ``config`` (``data``, or the built-in head generated and cached on
    first use) and its train and test splits, opened (:func:`~nerf_edu.avatar.insta.open_insta`)."""
    if config.data is None:
        from nerf_edu.avatar.scene import ensure_head_scene

        root = Path(ensure_head_scene(config.scene_size, config.scene_frames,
                                      n_test=config.n_scene_test,
                                      n_val=min(2, config.n_scene_test)))
    else:
        root = Path(config.data)
    splits = [open_insta(root, s, load_seg=False, load_depth=False,
                         allow_outside=config.allow_outside_paths) for s in ("train", "test")]
    return root, splits[0], splits[1]


def load_avatar_data(config: AvatarConfig, device: torch.device | str = "cpu") -> AvatarData:
    """:class:`AvatarData` of ``config`` on ``device``: the splits opened, nothing read yet."""
    with Stopwatch() as sw:
        root, train, test = open_splits(config)
        if config.train_frames is not None and config.train_frames < len(train):
            train = train.subset(range(config.train_frames))
        kw = store_options(config, device)
        data = AvatarData(root, FrameStore(train, **kw),
                          FrameStore(test, **{**kw, "cache_mb": min(config.cache_mb, 256.0)}))
    data.open_seconds = sw.seconds
    return data


def build_field(config: AvatarConfig, data: AvatarData) -> AvatarField:
    """The field of ``config`` with its box (the canonical mesh, or, for the static model, every
    tracked training mesh — read now — grown by the threshold) and mouth centre."""
    frames = data.train.frames
    if config.model == "avatar":
        verts = frames.canonical
    else:
        verts = np.concatenate([frames.frame(j).vertices for j in range(len(frames))])
    m = config.threshold
    spec = {**DEFAULT_AVATAR_CONFIG, **(config.field or {})}
    spec["aabb"] = [(verts.min(0) - m).tolist(), (verts.max(0) + m).tolist()]
    spec["expression"] = config.expression if config.model == "avatar" else "none"
    spec["mouth_center"] = mouth_region(frames.canonical).tolist()
    return AvatarField.from_config(spec)


# --------------------------------------------------------------------------------------------
# Evaluation: whole frames, in chunks of rays
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def render_frame(field: AvatarField, store: FrameStore, j: int, background: float = 1.0,
                 chunk: int = 8192, camera: tuple | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Image (H, W, 3) and opacity (H, W) of frame ``j`` of ``store``, rays at pixel centres
    and samples at segment midpoints; pixels whose rays cannot reach the mesh's band show the
    background without a query. ``camera``: ``(c2w, intrinsics)`` of another camera to see
    frame ``j`` (its mesh pose and expression) from, instead of the frame's own (the
    viewer)."""
    if camera is None:
        k = store.intrinsics
        x0, y0, x1, y1 = store.geometry(j).pixels
    else:
        k = camera[1]
        x0, y0, x1, y1 = store.geometry(j).grid.pixel_box(k, camera[0])
    image = torch.full((k.h * k.w, 3), float(background), device=store.device)
    opacity = torch.zeros(k.h * k.w, device=store.device)
    ys, xs = torch.meshgrid(torch.arange(y0, y1), torch.arange(x0, x1), indexing="ij")
    pixels = (ys * k.w + xs).reshape(-1).to(store.device)
    expression = torch.from_numpy(store.frames.frame(j).expression).to(store.device)
    for s in range(0, len(pixels), chunk):
        pix = pixels[s: s + chunk]
        samples = store.march(j, pix, camera=camera)
        out = render_samples(field, samples, expression, background)
        image[pix] = out.rgb
        opacity[pix] = out.opacity
    return image.reshape(k.h, k.w, 3).clamp(0, 1), opacity.reshape(k.h, k.w)


def frame_target(store: FrameStore, j: int, background: float = 1.0) -> torch.Tensor:
    """Frame ``j``'s ground-truth image (H, W, 3) composited over a grey level ``background``."""
    frame = store.frames.frame(j)
    a = torch.from_numpy(frame.alpha).float()[..., None] / 255
    return torch.from_numpy(frame.image).float() / 255 * a + background * (1 - a)


def eval_indices(n: int, frames: int | None) -> list[int]:
    """The frames an evaluation scores: all ``n`` (``frames`` None or 0), else ``frames`` evenly
    spaced over the split, first and last included."""
    if not frames or frames >= n:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, frames)})


@torch.no_grad()
def evaluate_avatar(field: AvatarField, store: FrameStore, frames: int | None = None,
                    show_progress: bool = False, on_frame=None) -> dict:
    """Mean PSNR / SSIM over ``frames`` evenly spaced frames of ``store`` (all when None or 0),
    images over white, one frame at a time (a progress bar counts them, ``show_progress``):
    ``{"psnr", "ssim", "frames", "seconds", "indices", "psnr_frames", "images"}`` with
    ``images`` holding the first frame's render only; ``on_frame(j, image)`` receives every
    render (e.g. :class:`FrameRenders`, which writes them)."""
    indices = eval_indices(len(store), frames)
    was_training = field.training
    field.eval()
    ps, pm, ss, images = [], [], [], []
    with Stopwatch() as sw:
        for j in progress(indices, desc=f"evaluating ({store.frames.split})",
                          disable=not show_progress or len(indices) < 2, leave=False):
            image, _ = render_frame(field, store, j)
            target = frame_target(store, j).to(image.device)
            ps.append(psnr(image, target))
            pm.append(masked_psnr(image, target, frame_mask(store, j).to(image.device)))
            ss.append(ssim(image, target))
            if not images:
                images.append(image.cpu())
            if on_frame is not None:
                on_frame(j, image)
    field.train(was_training)
    return {"psnr": float(np.mean(ps)), "psnr_mask": float(np.nanmean(pm)) if pm else math.nan,
            "ssim": float(np.mean(ss)), "frames": len(indices), "seconds": sw.seconds,
            "images": images, "indices": indices, "psnr_frames": ps}


def frame_mask(store: FrameStore, j: int) -> torch.Tensor:
    """(H, W) bool: the pixels of frame ``j`` inside its matte (alpha above one half)."""
    return torch.from_numpy(store.frames.frame(j).alpha > 127)


def trivial_baselines(train: FrameStore, test: FrameStore) -> dict:
    """What an avatar must beat: PSNR over every test frame (whole frame and inside its matte,
    over white, as :func:`evaluate_avatar` scores) of two answers that need no model — the
    **last** training frame shown for every test frame, and the **mean** training frame."""
    last = frame_target(train, len(train) - 1)
    mean = sum(frame_target(train, j) for j in range(len(train))) / len(train)
    out = {}
    for name, guess in (("last", last), ("mean", mean)):
        whole, inside = [], []
        for j in range(len(test)):
            target = frame_target(test, j)
            whole.append(psnr(guess, target))
            inside.append(masked_psnr(guess, target, frame_mask(test, j)))
        out[f"baseline_{name}_psnr"] = float(np.mean(whole))
        out[f"baseline_{name}_psnr_mask"] = float(np.nanmean(inside))
    return out


def side_by_side(truth: torch.Tensor, pred: torch.Tensor, gain: float = 4.0) -> torch.Tensor:
    """ground truth | prediction | error (|difference| × gain, grey) side by side."""
    err = ((pred - truth).abs().mean(-1, keepdim=True) * gain).clamp(0, 1).expand_as(pred)
    return torch.cat([truth, pred, err], dim=1)


class FrameRenders:
    """Writes ground truth | prediction | error of each frame it is given as
    ``FOLDER/NAME_JJJ.png`` (atomically), then, on :meth:`close`, all of them as the animated
    ``FOLDER/NAME.gif`` (imageio); :attr:`paths` lists the files."""

    def __init__(self, folder: str | Path, name: str, store: FrameStore) -> None:
        self.folder, self.name, self.store = Path(folder), name, store
        self.paths: list[Path] = []
        self._panels: list[np.ndarray] = []

    def __call__(self, j: int, image: torch.Tensor) -> None:
        panel = side_by_side(frame_target(self.store, j).to(image.device), image)
        path = self.folder / f"{self.name}_{j:03d}.png"
        write_png(path, panel)
        self.paths.append(path)
        self._panels.append((panel.cpu().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8))

    def close(self, fps: int = 10) -> list[Path]:
        import os

        import imageio.v3 as iio

        gif = self.folder / f"{self.name}.gif"
        tmp = gif.with_name(f".{gif.name}.tmp")
        iio.imwrite(tmp, np.stack(self._panels), duration=1000 / fps, loop=0, extension=".gif")
        os.replace(tmp, gif)
        self._panels = []
        return [*self.paths, gif]


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


@dataclass
class AvatarResult(RunResult):
    """What :func:`train_avatar` returns: a :class:`~nerf_edu.run.result.RunResult` (config,
    evaluation history, run folder, training seconds) plus the field, the data (``train``,
    ``test`` frame stores, reusable by another run on the same frames), the seconds from the
    call to the first step, and the files of the final evaluation's renders
    (``RUN/renders/test``: PNGs, then the GIF)."""

    field: AvatarField | None = None
    data: AvatarData | None = dataclasses.field(repr=False, default=None)
    first_step_seconds: float = 0.0
    renders: list[Path] = dataclasses.field(default_factory=list)
    report_name: ClassVar[str] = "avatar-train"


def draw_batch(config: AvatarConfig, store: FrameStore, batch_rays: int,
               generator: torch.Generator, step: int = 0):
    """The rays of step ``step``: ``frames_per_step`` distinct random frames of the step's
    window of training frames (all of them when their geometry fits the cache,
    :meth:`~nerf_edu.avatar.frames.FrameStore.window`), the rays shared among them, pixels
    uniform in each frame's band rectangle; samples jittered."""
    window = store.window(step, config.seed)
    k = min(config.frames_per_step, len(window), batch_rays)
    pick = torch.randperm(len(window), generator=generator, device=generator.device)[:k]
    frames = [window[i] for i in pick.tolist()]
    counts = [batch_rays // k + (i < batch_rays % k) for i in range(k)]
    pixels = [store.random_pixels(j, c, generator) for j, c in zip(frames, counts, strict=True)]
    return store.batch(frames, pixels, jitter=config.jitter, generator=generator)


class AvatarTraining(StepRun):
    """One run of :func:`train_avatar`, a step at a time (the driver:
    :class:`~nerf_edu.run.loop.StepRun`).

    Making one prepares the run folder (``resume``: reads its newest checkpoint), opens the
    splits (``data``: an :class:`AvatarData` to reuse) and builds the field; every training
    frame is then read in the background. :meth:`~nerf_edu.run.loop.StepRun.steps` trains;
    :meth:`result` is the run so far; :meth:`close` stops the background reads.
    """

    error = AvatarError
    report_name = "avatar-train"

    def __init__(self, config: AvatarConfig, *, out: str | Path | None = None,
                 resume: bool = False, data: AvatarData | None = None,
                 show_progress: bool = True, log=None, until: int | None = None) -> None:
        self.started = time.perf_counter()
        self.config, self.log, self.until, self.resume = config, log, until, resume
        self.show_progress = show_progress
        self.run_dir = None if out is None else Path(out)
        ckpt = prepare_run_dir(config, self.run_dir, resume, resumable=RESUMABLE,
                               error=AvatarError)
        self.device = device = resolve_device(config.device)
        # a damaged or foreign checkpoint stops here, before any frame is read
        state = None if ckpt is None else read_checkpoint(ckpt, config, resumable=RESUMABLE,
                                                          device=device)
        self.data = (load_avatar_data(config, device) if data is None
                     else data.matching(config, device))
        self.train, self.test = self.data.train, self.data.test
        # read every frame meanwhile: bad files show up early, and a step rarely waits
        self.train.frames.prefetch(workers=config.workers)
        torch.manual_seed(config.seed)
        self.field = build_field(config, self.data).to(device)
        self.optimizer = torch.optim.Adam(self.field.param_groups(config.lr), lr=config.lr,
                                          betas=(0.9, 0.99), eps=1e-15,
                                          fused=device.type in ("cpu", "cuda"))
        self.generator = torch.Generator(device=device).manual_seed(config.seed)
        # steps done; seconds of the steps; what max_seconds counts: steps and periodic
        # evaluations
        self.step_count, self.train_seconds, self.elapsed, self.history = 0, 0.0, 0.0, []
        if state is not None:
            restore(state, ckpt, {"field": self.field}, self.optimizer, self.generator)
            self.step_count, self.train_seconds = int(state["step"]), float(state["train_seconds"])
            self.elapsed = float(state.get("elapsed_seconds", self.train_seconds))
            self.history = read_metrics(self.run_dir, until_step=self.step_count)
        self.checkpoints = None if self.run_dir is None else self.run_dir / "checkpoints"
        self.guard = StepGuard(config.batch_rays, checkpoints=self.checkpoints,
                               error=AvatarError, log=log, lr=config.lr)
        self.since = {"samples": 0, "seconds": 0.0}
        self.first_step: float | None = None
        self.renders: list[Path] = []

    def opened(self):
        # bad input met while training (a damaged frame read on first use) removes a new
        # run's folder again
        return undo_new_run(self.run_dir, (DatasetError,), enabled=not self.resume)

    def batch_step(self, batch_rays: int) -> tuple[int, float, str | None]:
        """The algorithm of one step: ``(samples kept, loss, skipped)``."""
        config, g = self.config, self.generator
        # rays of a few random frames, their kept samples mapped to the canonical space
        batch = draw_batch(config, self.train, batch_rays, g, self.step_count + 1)
        if config.random_background:
            bg = torch.rand(len(batch.alpha), 3, generator=g, device=self.device)
        else:
            bg = torch.ones(len(batch.alpha), 3, device=self.device)
        a = batch.alpha[:, None]
        target = batch.colour * a + bg * (1 - a)
        # query the field at the kept samples + composite
        out = render_samples(self.field, batch.samples, batch.expression, bg)
        # loss: Huber photometric + mask
        loss = F.huber_loss(out.rgb, target, delta=config.huber_delta) + \
            config.mask_weight * torch.mean((out.opacity - batch.alpha) ** 2)
        # step, unless the loss or a gradient is not finite
        return batch.samples.n_kept, loss.item(), take_step(loss, self.optimizer)

    @property
    def finished(self) -> bool:
        """The planned steps are done, or the time budget (``max_seconds``) is spent."""
        c = self.config
        return self.step_count >= c.steps or (c.max_seconds is not None
                                              and self.elapsed >= c.max_seconds)

    def step(self) -> Step:
        """Take the next step, then, when due, evaluate and save a checkpoint."""
        config, step = self.config, self.step_count + 1
        self.first_step = self.first_step or time.perf_counter() - self.started
        with Stopwatch() as sw:
            for group in self.optimizer.param_groups:
                group["lr"] = learning_rate(config, step, self.elapsed)
            # one step; out of memory: the guard halves the batch and tries again
            n_samples, loss, skipped = self.guard.run(step, self.batch_step)
        self.guard.skipped(step, skipped)  # NaN / inf: no update; several in a row: stop
        self.train.frames.check()  # a frame the background reader found broken
        self.step_count = step
        self.train_seconds += sw.seconds
        self.elapsed += sw.seconds
        self.since["seconds"] += sw.seconds
        self.since["samples"] += n_samples
        last = self.finished
        if last:
            self.train.frames.wait()  # every training frame read and checked
        evaluation = None
        if step % config.eval_every == 0 or last:
            evaluation = self._evaluate(last, loss, n_samples)
            if not last and self.finished:  # that evaluation spent the rest of max_seconds:
                last = True  # the run ends here, with its evaluation of every test frame
                self.train.frames.wait()
                evaluation = self._evaluate(last, loss, n_samples)
        if self.run_dir is not None and (step % config.checkpoint_every == 0 or last):
            self.save({"field": self.field}, self.optimizer, self.generator, self.train_seconds,
                      elapsed_seconds=self.elapsed)
        return Step(step, loss, self.guard.batch_rays, n_samples, sw.seconds, evaluation, last)

    def _evaluate(self, last: bool, loss: float, n_samples: int) -> dict:
        """Test PSNR / SSIM: a few frames during training, all of them (and their renders) at
        the end; one metrics record, one log line, a render of the first frame scored."""
        config, train, test = self.config, self.train, self.test
        renders = (FrameRenders(self.run_dir / "renders" / "test", "test", test)
                   if last and self.run_dir is not None else None)
        ev = evaluate_avatar(self.field, test, frames=None if last else config.eval_frames,
                             show_progress=self.show_progress and last, on_frame=renders)
        if not last:
            self.elapsed += ev["seconds"]
        if renders is not None:
            self.renders = renders.close()
        stats = train.stats
        rec = record(config.method, seconds=self.train_seconds, psnr=ev["psnr"],
                     psnr_mask=ev["psnr_mask"], ssim=ev["ssim"], step=self.step_count,
                     loss=loss if math.isfinite(loss) else None, split="test",
                     frames=ev["frames"], samples=n_samples,
                     samples_per_second=self.since["samples"] / max(self.since["seconds"],
                                                                     1e-12),
                     eval_seconds=ev["seconds"], batch_rays=self.guard.batch_rays,
                     skipped_steps=self.guard.skipped_steps,
                     dropped_fraction=1.0 - stats["kept"] / max(stats["samples"], 1),
                     first_step_seconds=self.first_step, elapsed_seconds=self.elapsed,
                     geometry_seconds=stats["geometry_seconds"], frames_read=train.frames.n_read)
        self.history.append(rec)
        self.since.update(samples=0, seconds=0.0)
        if self.log is not None:
            self.log(f"step {self.step_count:6d}  {self.train_seconds:7.1f} s  test PSNR "
                     f"{ev['psnr']:6.2f} dB  SSIM {ev['ssim']:.3f} ({ev['frames']} frames)  "
                     f"{rec['samples_per_second']:.3g} samples/s")
        if self.run_dir is not None:
            write_png(self.run_dir / "renders" / f"step_{self.step_count:07d}.png",
                      side_by_side(frame_target(test, ev["indices"][0]), ev["images"][0]))
        return rec

    def close(self) -> None:
        """Stop reading training frames in the background."""
        self.train.frames.close()

    def result(self) -> AvatarResult:
        """The run so far."""
        return AvatarResult(self.config, self.history, self.run_dir, self.train_seconds,
                            field=self.field, data=self.data,
                            first_step_seconds=self.first_step or 0.0, renders=self.renders)


def train_avatar(config: AvatarConfig, *, out: str | Path | None = None, resume: bool = False,
                 data: AvatarData | None = None, show_progress: bool = True, log=None,
                 until: int | None = None, on_start=None) -> AvatarResult:
    """Train ``config`` (see the module docstring; every step of an :class:`AvatarTraining`)
    and return an :class:`AvatarResult`.

    out: run folder (None keeps nothing on disk); resume: continue from its newest checkpoint
    (bit-identical on the CPU); data: an :class:`AvatarData` to reuse (``result.data`` of a
    run on the same frames: its frames are already read); log: called with one line per
    evaluation; until: stop after this step as if interrupted; on_start: called with the
    :class:`AvatarTraining` before its first step (``train --view`` attaches its viewer).
    """
    run = AvatarTraining(config, out=out, resume=resume, data=data,
                         show_progress=show_progress, log=log, until=until)
    if on_start is not None:
        on_start(run)
    for _ in run.steps(show_progress):
        pass
    run.close()
    return run.result()
