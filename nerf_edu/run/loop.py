"""A run, a step at a time: what both trainers' runs share (:class:`StepRun`), and what each of
their steps reports (:class:`Step`).

A trainer's run (:class:`nerf_edu.train.Training`, :class:`nerf_edu.avatar.train.AvatarTraining`)
builds everything in its constructor — data, model, optimiser, what a checkpoint restores — and
defines :meth:`StepRun.step`, its algorithm. :meth:`StepRun.steps` drives it: it locks the run
folder, writes a new run's ``config.json`` at the first step (so that a run that fails to load
leaves no empty folder), and yields a :class:`Step` after each step until the run is
:attr:`~StepRun.finished`. ``train(config)`` runs every step; a benchmark drives several runs one
step each in turn, so that its figures come from the trainer's own code and settings.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import torch

from nerf_edu.instrument import progress
from nerf_edu.run.checkpoint import save_checkpoint
from nerf_edu.run.result import RunError
from nerf_edu.run.runs import lock_run_dir, snapshot, write_metrics

__all__ = ["Step", "StepRun"]


@dataclass(frozen=True)
class Step:
    """One step of a run, as :meth:`StepRun.steps` yields it."""

    step: int  #: its number, 1 … config.steps
    loss: float  #: its loss (not finite: the step was skipped, nothing updated)
    rays: int  #: rays in its batch
    samples: int  #: field evaluations of its batch
    seconds: float  #: wall seconds of the step (evaluation and checkpoint not included)
    evaluation: dict | None  #: the metrics record this step wrote, if it evaluated
    last: bool  #: the run is finished after it


class StepRun:
    """The driver of a trainer's run. A subclass sets, in its constructor, ``config`` (with
    ``steps``, ``method``, ``keep_checkpoints``, ``to_json``), ``run_dir`` (None: nothing on
    disk), ``resume``, ``until`` (stop after this step, as if interrupted; None: no stop),
    ``history`` (the evaluation records), ``step_count`` (the steps done) and
    ``checkpoints`` (``run_dir / "checkpoints"``), and defines :meth:`step`."""

    #: the error a run raises (a :class:`~nerf_edu.run.result.RunError`)
    error: type[Exception] = RunError
    #: the name of the run's metrics report
    report_name: str = "train"
    config: object
    run_dir: Path | None
    resume: bool
    until: int | None
    history: list[dict]
    step_count: int
    checkpoints: Path | None
    #: held around each step when set (``train --view``: the viewer's renders wait for it, and
    #: a step waits for a render in progress), then ``on_step(step)`` is called; a run without
    #: them steps exactly as before
    step_lock: contextlib.AbstractContextManager | None = None
    on_step: Callable[[Step], None] | None = None
    #: called once when :meth:`steps` stops (finished, interrupted or failed)
    on_end: Callable[[], None] | None = None

    @property
    def finished(self) -> bool:
        """The planned steps are done."""
        return self.step_count >= self.config.steps

    def step(self) -> Step:
        """Take the next step (and, when due, evaluate and save)."""
        raise NotImplementedError

    def opened(self) -> contextlib.AbstractContextManager:
        """The context the steps run in (none by default)."""
        return contextlib.nullcontext()

    def steps(self, show_progress: bool = False) -> Iterator[Step]:
        """Train until :attr:`finished` (or step ``until``), yielding each :class:`Step`. The
        run folder is locked while it runs; a new run's folder is written at the first step,
        once data and model are built (no empty runs)."""
        try:
            yield from self._steps(show_progress)
        finally:
            if self.on_end is not None:
                self.on_end()

    def _steps(self, show_progress: bool) -> Iterator[Step]:
        config = self.config
        with self.opened(), lock_run_dir(self.run_dir, self.error, new_run=not self.resume):
            if self.run_dir is not None and not self.resume:
                self.checkpoints.mkdir(parents=True, exist_ok=True)
                config.to_json(self.run_dir / "config.json")
                self.resume = True  # a second call of steps() continues this run
            with progress(total=config.steps, initial=self.step_count, desc=config.method,
                          disable=not show_progress) as bar:
                while not self.finished and (self.until is None
                                             or self.step_count < self.until):
                    with self.step_lock or contextlib.nullcontext():
                        step = self.step()
                    if self.on_step is not None:
                        self.on_step(step)
                    bar.update(1)
                    if step.evaluation is not None:
                        bar.set_postfix(psnr=f"{step.evaluation['psnr']:.2f}")
                    yield step
            self.write_metrics()

    def write_metrics(self) -> None:
        """``RUN/metrics.json``: every evaluation record so far (nothing without a folder)."""
        if self.run_dir is not None:
            write_metrics(self.run_dir, self.report_name, self.history)

    def save(self, modules: dict, optimizer: torch.optim.Optimizer, generator: torch.Generator,
             train_seconds: float, **extra) -> None:
        """A checkpoint of this step (:func:`~nerf_edu.run.runs.snapshot` of ``modules``,
        ``optimizer``, ``generator`` and ``extra``), then the metrics."""
        save_checkpoint(self.checkpoints, self.step_count,
                        snapshot(modules, optimizer, generator, train_seconds, self.config,
                                 **extra), keep=self.config.keep_checkpoints)
        self.write_metrics()
