r"""The learning-rate schedule both trainers follow: NeRF's exponential decay from ``lr`` to
``lr_final``, :math:`\eta = \eta_0 (\eta_f/\eta_0)^{p}`, with :math:`p` the fraction of the run
done — of its steps, or, for a config with a time budget (``max_seconds``), the larger of that
and the fraction of the seconds spent.

>>> from types import SimpleNamespace
>>> cfg = SimpleNamespace(lr=1e-2, lr_final=1e-3, steps=100, max_seconds=None)
>>> round(learning_rate(cfg, 50), 6)   # half way: the geometric mean
0.003162
"""

from __future__ import annotations

__all__ = ["learning_rate"]


def learning_rate(config, step: int, seconds: float = 0.0) -> float:
    """The learning rate at ``step`` (after ``seconds`` of the run) for any config with ``lr``,
    ``lr_final``, ``steps`` and, optionally, ``max_seconds``."""
    done = min(step, config.steps) / config.steps
    max_seconds = getattr(config, "max_seconds", None)
    if max_seconds is not None:
        done = max(done, min(1.0, seconds / max_seconds))
    return config.lr * (config.lr_final / config.lr) ** done
