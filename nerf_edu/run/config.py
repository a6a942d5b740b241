"""What both trainers' configurations share: a JSON round trip (:class:`JsonConfig`) and the
checks that name an option and its fix in one ValueError.

>>> check_positive_ints(type("C", (), {"steps": 0})(), ("steps",))
Traceback (most recent call last):
...
ValueError: steps: must be a positive integer, got 0; use an integer >= 1
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import TypeVar

__all__ = ["MAX_SCENE_SIZE", "JsonConfig", "RunConfig", "check_device", "check_positive_ints",
           "check_positive_numbers", "check_scene_size"]

#: The largest built-in scene, in pixels per side (rendered procedurally on the CPU: 4096² px
#: per view is already minutes; beyond it a typo such as 10000 would only exhaust memory).
MAX_SCENE_SIZE = 4096


def check_device(device: object) -> None:
    """Raise ValueError unless ``device`` is ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.

    >>> check_device("cuda:1")
    >>> check_device("tpu")
    Traceback (most recent call last):
    ...
    ValueError: device: expected auto, cpu, cuda or cuda:N, got 'tpu'; use one of those
    """
    import re

    if not (isinstance(device, str) and re.fullmatch(r"auto|cpu|cuda(:\d+)?", device)):
        raise ValueError(f"device: expected auto, cpu, cuda or cuda:N, got {device!r}; use one "
                         "of those")


def check_positive_ints(config: object, names: tuple[str, ...]) -> None:
    """Raise ValueError naming the first of ``config``'s fields ``names`` that is not an
    integer >= 1 (a huge count is valid: steps=10**9 trains until stopped)."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}: must be a positive integer, got {value!r}; use an "
                             "integer >= 1")


def check_positive_numbers(config: object, names: tuple[str, ...]) -> None:
    """Raise ValueError naming the first of ``config``'s fields ``names`` that is not a finite
    number > 0."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not (isinstance(value, (int, float))
                                           and math.isfinite(value) and value > 0):
            raise ValueError(f"{name}: must be a positive number, got {value!r}; use a "
                             "finite number > 0")


def check_scene_size(name: str, value: object) -> None:
    """Raise ValueError unless ``value`` is a whole number of pixels in 1..MAX_SCENE_SIZE."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_SCENE_SIZE:
        raise ValueError(f"{name}: must be a whole number of pixels in 1..{MAX_SCENE_SIZE}, got "
                         f"{value!r}; use e.g. 64")


_C = TypeVar("_C", bound="JsonConfig")


class JsonConfig:
    """JSON round trip shared by the trainers' configuration dataclasses: ``to_dict``,
    ``to_json`` (atomic when written to a file), ``from_dict`` (unknown keys are an error that
    names them) and ``from_json`` (text or a path such as ``RUN/config.json``)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self, path: str | Path | None = None) -> str:
        """The config as JSON text (written to ``path`` atomically when given)."""
        text = json.dumps(self.to_dict(), indent=2, sort_keys=False) + "\n"
        if path is not None:
            path = Path(path)
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(text)
            os.replace(tmp, path)
        return text

    @classmethod
    def from_dict(cls: type[_C], data: dict) -> _C:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(
                f"config: unknown option(s) {unknown}; remove them "
                f"(known: {', '.join(sorted(names))})"
            )
        return cls(**data)

    @classmethod
    def from_json(cls: type[_C], text_or_path: str | Path) -> _C:
        """Load from JSON text or from a file path (e.g. ``RUN/config.json``)."""
        text = str(text_or_path)
        if not text.lstrip().startswith("{"):
            path = Path(text_or_path)
            try:
                text = path.read_text()
            except OSError as err:
                raise ValueError(f"{path}: cannot read config ({err.strerror})") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"config: not valid JSON ({err.msg} at line {err.lineno})") from None
        return cls.from_dict(data)


@dataclasses.dataclass
class RunConfig(JsonConfig):
    """The options every run has, whatever it trains; each trainer's config extends it with
    its own (and its own defaults: a trainer re-declares a field to change its default).

    data: the capture folder (None: the trainer's built-in scene, generated on first use);
    allow_outside_paths: let the capture's files lie outside its folder; model: which model
    the trainer builds; field: JSON merged into that model's field config; steps, batch_rays,
    lr → lr_final (:mod:`nerf_edu.run.schedule`), seed (every random draw), device
    (``auto | cpu | cuda[:N]``); eval_every, checkpoint_every and keep_checkpoints: how often
    the run is measured and saved, and how many checkpoints it keeps; max_seconds: stop
    training at this many seconds (training steps and periodic evaluations), evaluate and save
    (None: no time limit) — the learning-rate schedule then follows the elapsed fraction of the
    time (:mod:`nerf_edu.run.schedule`).
    """

    data: str | None = None
    allow_outside_paths: bool = False
    model: str = ""
    field: dict | None = None
    steps: int = 1000
    batch_rays: int = 256
    lr: float = 1e-2
    lr_final: float = 1e-3
    seed: int = 0
    device: str = "auto"
    eval_every: int = 100
    checkpoint_every: int = 100
    keep_checkpoints: int = 2
    max_seconds: float | None = None

    def check_run_options(self) -> None:
        """Raise one ValueError naming the first shared option with an unusable value."""
        check_positive_ints(self, ("steps", "batch_rays", "eval_every", "checkpoint_every",
                                   "keep_checkpoints"))
        check_positive_numbers(self, ("lr", "lr_final"))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {self.seed!r}; use 0 or more")
        if self.field is not None and not isinstance(self.field, dict):
            raise ValueError(f"field: must be a JSON object (dict) of the field's config, got "
                             f"{type(self.field).__name__}; pass an object such as "
                             "'{\"encoding\": {\"n_levels\": 8}}'")
        if not isinstance(self.allow_outside_paths, bool):
            raise ValueError(f"allow_outside_paths: must be true or false, got "
                             f"{self.allow_outside_paths!r}; use one of those")
        check_device(self.device)
        if self.max_seconds is not None and (
            isinstance(self.max_seconds, bool) or not isinstance(self.max_seconds, (int, float))
            or not (math.isfinite(self.max_seconds) and self.max_seconds > 0)
        ):
            raise ValueError(f"max_seconds: must be a positive number of seconds (or null for "
                             f"no limit), got {self.max_seconds!r}; use e.g. 600")
