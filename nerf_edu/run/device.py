"""Which device a run uses: ``--device auto | cpu | cuda | cuda:N``."""

from __future__ import annotations

import torch

__all__ = ["DeviceError", "resolve_device"]


class DeviceError(ValueError):
    """The device asked for is not there; the message says what to use instead."""


def resolve_device(name: str = "auto") -> torch.device:
    """``auto`` → CUDA when available, else CPU; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise DeviceError("device: CUDA was asked for but no GPU is visible; use --device cpu")
    return torch.device(name)
