"""Run folders and the faults a long run meets, shared by both trainers (``--model nerf | ngp |
voxel`` in :mod:`nerf_edu.train.trainer`, the head avatar in :mod:`nerf_edu.avatar.train`).

A run folder holds ``config.json``, ``metrics.json``, ``checkpoints/`` and ``renders/``. Every
file in it is written to a temporary name and renamed over the real one (:func:`os.replace` is
atomic), so a process killed at any instant — inside a step, while a checkpoint, the metrics or a
render are written, during an evaluation — leaves only complete files under real names, and
``--resume`` continues from the newest complete checkpoint.

What this module checks, and the one-line errors it raises instead of training on:

* resuming with options that change what is learned (:func:`prepare_run_dir`);
* a checkpoint that is truncated or corrupt, written by another model or trainer, written with
  another config, whose tensors do not fit the model, or that holds NaN / inf weights
  (:func:`read_checkpoint`, :func:`restore`) — nothing in the run folder is touched before these
  checks pass;
* two processes training into the same folder (:func:`lock_run_dir`);
* a step whose loss or gradient is not finite: the update is skipped, and after
  :attr:`StepGuard.limit` such steps in a row the run stops, naming the last good checkpoint;
* a step that runs out of memory: the batch is halved and the step retried, down to
  :attr:`StepGuard.min_batch` rays; below that the run stops cleanly (:meth:`StepGuard.run`).

Determinism. On the CPU a run is a function of its config and seed: every random draw comes from
one checkpointed ``torch.Generator`` and the CPU kernels used here are deterministic for a fixed
thread count, so an interrupted-and-resumed run reproduces an uninterrupted one bit for bit
(tests/test_faults.py checks it across SIGKILLs). On CUDA it cannot be promised: ``index_add_``
and ``index_put`` with accumulation (the hash grid's backward pass, the packed compositing's
per-ray sums), ``scatter_reduce_`` (the occupancy grid update) and ``embedding_bag``'s backward
use atomic additions whose order varies from run to run, so results differ in the last bits and
drift apart over a run; metrics then agree within the seed-to-seed noise, not bit for bit.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from nerf_edu.instrument import Report
from nerf_edu.run.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint

__all__ = ["StepGuard", "is_out_of_memory", "lock_run_dir", "open_run", "prepare_run_dir",
           "read_checkpoint", "read_metrics", "read_run_config", "restore", "snapshot",
           "take_step", "undo_new_run", "write_metrics", "write_png"]


# --------------------------------------------------------------------------------------------
# The run folder
# --------------------------------------------------------------------------------------------


def read_run_config(config_cls, run_dir: Path, error: type[Exception]):
    """``RUN/config.json`` as a ``config_cls``; unreadable or invalid is a one-line error."""
    path = Path(run_dir) / "config.json"
    try:
        return config_cls.from_json(path)
    except (ValueError, TypeError) as err:
        detail = str(err).removeprefix(f"{path}: ").removeprefix("config: ")
        raise error(f"{path}: {detail}; restore the file or start a new --out") from None


def open_run(run_dir: str | Path, config_cls, *, resumable: set[str], error: type[Exception],
             device: torch.device | str = "cpu"):
    """``(config, checkpoint path, state)`` of an existing run folder's newest checkpoint,
    checked by :func:`read_checkpoint` (what `nerf-edu eval` and `render` read)."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise error(f"{run_dir}: not a run folder (no config.json); pass the --out of a "
                    "`nerf-edu train` run")
    config = read_run_config(config_cls, run_dir, error)
    ckpt = latest_checkpoint(run_dir / "checkpoints")
    if ckpt is None:
        raise error(f"{run_dir}/checkpoints: no checkpoint yet; train longer first")
    return config, ckpt, read_checkpoint(ckpt, config, resumable=resumable, device=device)


def prepare_run_dir(config, run_dir: Path | None, resume: bool, *, resumable: set[str],
                    error: type[Exception]) -> Path | None:
    """Check ``run_dir`` for a new run (it must not hold one) or for ``resume`` (it must, with
    the same config up to the ``resumable`` options); returns the checkpoint to resume from
    (None: start at step 0). Writes nothing."""
    if run_dir is None:
        if resume:
            raise error("resume: needs the run folder (--out RUN)")
        return None
    if run_dir.exists() and not run_dir.is_dir():
        raise error(f"{run_dir}: is a file, not a folder; pass another --out")
    config_file = run_dir / "config.json"
    if not resume:
        if config_file.is_file():
            raise error(f"{run_dir}: already holds a run; pass --resume to continue it or "
                        "choose another --out")
        return None
    if not config_file.is_file():
        raise error(f"{run_dir}: no config.json to resume; train without --resume first")
    saved = read_run_config(type(config), run_dir, error).to_dict()
    asked = json.loads(config.to_json())
    differ = [k for k, v in asked.items() if saved.get(k) != v and k not in resumable]
    if differ:
        detail = ", ".join(f"{k}: run has {saved.get(k)!r}, asked {asked[k]!r}" for k in differ)
        raise error(f"{config_file}: resume with a different config ({detail}); drop those "
                    "options or start a new --out")
    return latest_checkpoint(run_dir / "checkpoints")


@contextlib.contextmanager
def lock_run_dir(run_dir: Path | None, error: type[Exception],
                 new_run: bool = False) -> Iterator[None]:
    """Hold an exclusive lock on ``RUN/.lock`` while training, so a second process training
    into the same folder stops with an error instead of interleaving checkpoints. The lock is
    the kernel's (``flock``): a killed process releases it. No-op where ``fcntl`` is missing.
    ``new_run``: once locked, the folder must still hold no run (another process may have
    written one since :func:`prepare_run_dir` looked)."""
    if run_dir is None:
        yield
        return
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / ".lock", "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise error(f"{run_dir}: another process is training into this folder; wait for it "
                        "or choose another --out") from None
        if new_run and (run_dir / "config.json").is_file():
            fcntl.flock(fh, fcntl.LOCK_UN)
            raise error(f"{run_dir}: already holds a run (written while this one loaded its "
                        "data); pass --resume to continue it or choose another --out")
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


@contextlib.contextmanager
def undo_new_run(run_dir: Path | None, errors: tuple[type[BaseException], ...],
                 enabled: bool = True) -> Iterator[None]:
    """Leave ``run_dir`` as it was found when one of ``errors`` (bad input met while training,
    e.g. a damaged frame read on first use) ends a new run before it wrote its first
    checkpoint: every entry the run created (``config.json``, ``checkpoints/``, ``renders/``,
    ``.lock``, the folder itself if it was new) is removed; nothing that was there before is
    touched. Once a checkpoint exists the run folder is kept as it is, so that the run can be
    resumed after the input is fixed."""
    import shutil

    if run_dir is None or not enabled:
        yield
        return
    existed = run_dir.is_dir()
    before = {p.name for p in run_dir.iterdir()} if existed else set()
    try:
        yield
    except errors:
        if not latest_checkpoint(run_dir / "checkpoints"):
            for path in run_dir.iterdir() if run_dir.is_dir() else ():
                if path.name not in before:
                    if path.is_dir() and not path.is_symlink():
                        shutil.rmtree(path, ignore_errors=True)
                    else:
                        path.unlink(missing_ok=True)
            if not existed:
                with contextlib.suppress(OSError):
                    run_dir.rmdir()
        raise


def read_metrics(run_dir: Path, until_step: int | None = None) -> list[dict]:
    """The evaluation records of ``RUN/metrics.json`` ([] when there is none yet), those after
    ``until_step`` left out (what a resumed run keeps of a run that went on past its
    checkpoint)."""
    path = Path(run_dir) / "metrics.json"
    records = Report.from_json(path).records if path.is_file() else []
    return [r for r in records if until_step is None or r.get("step", 0) <= until_step]


def write_metrics(run_dir: Path, name: str, history: list[dict]) -> None:
    """``RUN/metrics.json``: the report ``name`` of the records ``history`` (atomic)."""
    Report(name, history).to_json(Path(run_dir) / "metrics.json")


def write_png(path: Path, image: torch.Tensor) -> None:
    """An (H, W, 3) image in [0, 1] as an 8-bit PNG, written atomically."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = (image.detach().cpu().clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
    tmp = path.with_name(f".{path.name}.tmp")
    Image.fromarray(arr).save(tmp, format="PNG")
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------
# Checkpoints: read, check, restore
# --------------------------------------------------------------------------------------------


def _tensors(tree, prefix: str = "") -> Iterator[tuple[str, torch.Tensor]]:
    if isinstance(tree, torch.Tensor):
        yield prefix, tree
    elif isinstance(tree, dict):
        for key, value in tree.items():
            yield from _tensors(value, f"{prefix}.{key}" if prefix else str(key))


def read_checkpoint(path: Path, config, *, resumable: set[str],
                    device: torch.device | str = "cpu") -> dict:
    """Load ``path`` (``weights_only=True``) and check that it belongs to a run of ``config``:
    written by the same trainer and model, with the same config up to the ``resumable``
    options, and with finite weights. Any mismatch is a one-line :class:`CheckpointError`."""
    state = load_checkpoint(path, map_location=device)
    try:
        saved = json.loads(state.get("config", ""))
    except (TypeError, json.JSONDecodeError):
        saved = None
    if not isinstance(saved, dict):
        raise CheckpointError(f"{path}: holds no config; it was not written by `nerf-edu "
                              "train`; delete it to resume from the one before")
    asked = json.loads(config.to_json())
    if set(saved) != set(asked):
        kind = "an avatar" if "threshold" in saved else "a NeRF / grid"
        raise CheckpointError(f"{path}: a checkpoint of {kind} run (--model "
                              f"{saved.get('model')}), not of this {type(config).__name__} run "
                              f"(--model {asked.get('model')}); move it back to its own run "
                              "folder or start a new --out")
    if saved.get("model") != asked.get("model"):
        raise CheckpointError(f"{path}: a checkpoint of a --model {saved.get('model')} run, but "
                              f"this run trains --model {asked.get('model')}; move it back to "
                              "its own run folder or start a new --out")
    differ = [k for k in asked if k not in resumable and saved[k] != asked[k]]
    if differ:
        detail = ", ".join(f"{k}: checkpoint {saved[k]!r}, run {asked[k]!r}" for k in differ)
        raise CheckpointError(f"{path}: written with another config ({detail}); it belongs to "
                              "another run: move it out of this run's checkpoints/")
    for name, tensor in _tensors(state.get("modules", {})):
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise CheckpointError(f"{path}: {name} holds NaN or inf; delete this checkpoint to "
                                  "resume from the one before")
    return state


def restore(state: dict, path: Path, modules: dict[str, torch.nn.Module | None],
            optimizer: torch.optim.Optimizer | None = None,
            generator: torch.Generator | None = None) -> None:
    """Load the modules' (and, given, the optimiser's and generator's) state from ``state``;
    tensors that do not fit (another field size, another optimiser) are a one-line error."""
    try:
        for name, module in modules.items():
            if module is not None:
                module.load_state_dict(state["modules"][name])
        if optimizer is not None:
            optimizer.load_state_dict(state["optimizer"])
        if generator is not None:
            generator.set_state(state["generator"].to("cpu"))
    except (KeyError, RuntimeError, ValueError, TypeError) as err:
        detail = " ".join(str(err).split())[:160]
        raise CheckpointError(f"{path}: does not fit this run's model ({type(err).__name__}: "
                              f"{detail}); it belongs to another run: move it out of "
                              "checkpoints/") from None


def snapshot(modules: dict[str, torch.nn.Module | None], optimizer: torch.optim.Optimizer,
             generator: torch.Generator, train_seconds: float, config, **extra) -> dict:
    """The state :func:`restore` reads back, as saved by :func:`save_checkpoint`."""
    return {"modules": {k: m.state_dict() for k, m in modules.items() if m is not None},
            "optimizer": optimizer.state_dict(), "generator": generator.get_state(),
            "train_seconds": float(train_seconds), "config": config.to_json(), **extra}


# --------------------------------------------------------------------------------------------
# A step that can fail: non-finite loss or gradient, out of memory
# --------------------------------------------------------------------------------------------


def is_out_of_memory(err: BaseException) -> bool:
    """True for CUDA's ``torch.OutOfMemoryError`` and the CPU allocator's failure."""
    if isinstance(err, torch.OutOfMemoryError | MemoryError):
        return True
    text = str(err)
    return isinstance(err, RuntimeError) and ("can't allocate memory" in text
                                              or "out of memory" in text)


def take_step(loss: torch.Tensor, optimizer: torch.optim.Optimizer) -> str | None:
    """Back-propagate ``loss`` and step ``optimizer`` — unless the loss or a gradient is not
    finite, in which case nothing is updated. Returns None when the parameters moved (or there
    was nothing to learn), else what was not finite."""
    optimizer.zero_grad(set_to_none=True)
    if not bool(torch.isfinite(loss.detach())):
        return f"loss is {loss.item()}"
    if not loss.requires_grad:  # e.g. a batch whose rays all missed the occupied cells
        return None
    loss.backward()
    grads = [p.grad for group in optimizer.param_groups for p in group["params"]
             if p.grad is not None]
    # one fused pass over all gradients (a NaN or inf anywhere makes the norm non-finite)
    if grads and not bool(torch.nn.utils.get_total_norm(grads).isfinite()):
        optimizer.zero_grad(set_to_none=True)
        return "the gradient is not finite (NaN or inf)"
    optimizer.step()
    return None


class StepGuard:
    """Runs each training step and decides what a failed one means.

    ``run(step, fn)`` calls ``fn(batch_rays)``; when it runs out of memory the batch is halved
    and ``fn`` called again (the step is reported through ``log``), down to ``min_batch`` rays,
    below which the run stops with ``error``. ``skipped(step, reason)`` records a step whose
    update :func:`take_step` refused; ``limit`` such steps in a row stop the run. Both stops name
    the newest checkpoint in ``checkpoints`` (untouched: the failed steps are never saved).
    """

    def __init__(self, batch_rays: int, *, checkpoints: Path | None, error: type[Exception],
                 log: Callable[[str], None] | None = None, limit: int = 3,
                 min_batch: int = 16, lr: float | None = None):
        self.batch_rays, self.checkpoints, self.error = int(batch_rays), checkpoints, error
        self.log = log if log is not None else (lambda line: None)
        self.limit, self.min_batch, self.lr = limit, min(min_batch, int(batch_rays)), lr
        self.bad_in_row, self.skipped_steps, self.oom_steps = 0, 0, 0
        #: the most rays that fitted in memory (a caller that resizes batches stays below it)
        self.cap = 2**62

    def _last_good(self) -> str:
        ckpt = None if self.checkpoints is None else latest_checkpoint(self.checkpoints)
        return f"last good checkpoint: {ckpt}" if ckpt else "no checkpoint written yet"

    def run(self, step: int, fn: Callable[[int], object]):
        while True:
            try:
                return fn(self.batch_rays)
            except (RuntimeError, MemoryError) as err:
                if not is_out_of_memory(err):
                    raise
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
            self.oom_steps += 1
            if self.batch_rays // 2 < self.min_batch:
                raise self.error(f"step {step}: out of memory even with {self.batch_rays} rays "
                                 f"per batch; stopped ({self._last_good()}); resume on a "
                                 "device with more memory or lower --batch-rays")
            self.batch_rays //= 2
            self.cap = self.batch_rays
            self.log(f"step {step}: out of memory; retrying with --batch-rays {self.batch_rays}")

    def skipped(self, step: int, reason: str | None) -> None:
        if reason is None:
            self.bad_in_row = 0
            return
        self.bad_in_row += 1
        self.skipped_steps += 1
        if self.bad_in_row >= self.limit:
            lr = f" with a lower --lr (now {self.lr})" if self.lr is not None else ""
            raise self.error(f"step {step}: {reason} in {self.bad_in_row} steps in a row; "
                             f"stopped ({self._last_good()}); resume{lr}")
        self.log(f"step {step}: {reason}; update skipped (no NaN reaches the weights)")

