"""What every run returns and raises: :class:`RunResult` (a trainer's result extends it with
what it trained) and :class:`RunError` (each trainer's error derives from it, so a caller that
drives either catches one type)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar

from nerf_edu.instrument import Report

__all__ = ["RunError", "RunResult"]


class RunError(ValueError):
    """A run cannot start or continue as asked; the message says what to change."""


@dataclasses.dataclass
class RunResult:
    """A finished (or stopped) run: its config, the evaluation history (one
    :func:`nerf_edu.instrument.record` per evaluation, as ``RUN/metrics.json`` holds them),
    the run folder (None: nothing was kept on disk) and the seconds spent in training steps."""

    config: Any
    history: list[dict]
    run_dir: Path | None = None
    train_seconds: float = 0.0
    #: the name of the run's :class:`~nerf_edu.instrument.Report` (metrics.json)
    report_name: ClassVar[str] = "train"

    @property
    def final(self) -> dict:
        """The last evaluation's record ({} before the first)."""
        return self.history[-1] if self.history else {}

    def report(self) -> Report:
        return Report(self.report_name, list(self.history))
