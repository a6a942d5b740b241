"""Checkpoints: state_dicts written atomically, read back with ``weights_only=True``.

A checkpoint is a plain dict of tensors, numbers and strings — the models' and optimiser's
``state_dict()``, the step, the random generators' states, the training clock and the config as
JSON — saved with :func:`torch.save` to a temporary file in the same folder, flushed to disk and
renamed over the final name (:func:`os.replace` is atomic), so a crash never leaves a
half-written checkpoint under a real name. Loading uses ``torch.load(weights_only=True)``:
no pickled code is ever executed. torch's zip format keeps no checksum of the tensor bytes (a
flipped block of a stored tensor loads without complaint), so every checkpoint carries a BLAKE2b
digest of all its entries, checked on load: a damaged file is an error, never silently wrong
weights.
"""

from __future__ import annotations

import hashlib
import os
import re
from pathlib import Path

import torch

__all__ = ["CheckpointError", "checkpoint_path", "latest_checkpoint", "load_checkpoint",
           "save_checkpoint"]

#: 2: the modules' state dicts under ``modules`` (nerf_edu.run.runs.snapshot).
FORMAT = 2
_NAME = re.compile(r"^step_(\d+)\.pt$")


class CheckpointError(ValueError):
    """A checkpoint cannot be used; the message names the file and what to do."""


def checkpoint_path(folder: Path, step: int) -> Path:
    return Path(folder) / f"step_{step:07d}.pt"


def save_checkpoint(folder: str | Path, step: int, state: dict, keep: int = 2) -> Path:
    """Write ``state`` (plus ``step`` and a format number) as ``folder/step_XXXXXXX.pt``
    atomically, then delete all but the newest ``keep`` checkpoints."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.glob(".step_*.pt.tmp"):  # left by a process killed while writing
        stale.unlink(missing_ok=True)
    path = checkpoint_path(folder, step)
    tmp = path.with_name(f".{path.name}.tmp")
    state = {**state, "step": int(step), "format": FORMAT}
    state["digest"] = digest(state)
    with open(tmp, "wb") as fh:
        torch.save(state, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_folder(folder)  # the rename itself survives a power cut
    for old in list_checkpoints(folder)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def digest(state: dict) -> str:
    """BLAKE2b of every entry of ``state`` except ``digest`` (keys, types, shapes and bytes of
    tensors, values of numbers and strings), in a fixed order."""
    h = hashlib.blake2b(digest_size=16)

    def feed(key: str, value) -> None:
        h.update(key.encode())
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(value, dict):
            for k in sorted(value, key=str):
                if not (key == "" and k == "digest"):
                    feed(f"{key}/{k}", value[k])
        elif isinstance(value, list | tuple):
            for i, v in enumerate(value):
                feed(f"{key}[{i}]", v)
        else:
            h.update(repr(value).encode())

    feed("", state)
    return h.hexdigest()


def _fsync_folder(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms that cannot open a folder
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def list_checkpoints(folder: str | Path) -> list[Path]:
    """Complete checkpoints in ``folder``, oldest first (temporary files are ignored)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(folder: str | Path) -> Path | None:
    found = list_checkpoints(folder)
    return found[-1] if found else None


def _unreadable(path: Path, err: Exception) -> str:
    """Why ``torch.load`` could not read ``path``, in words."""
    import zipfile

    if path.stat().st_size == 0:
        return "empty file (a write that never finished)"
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive
        return "not a complete checkpoint (truncated, or not a file torch.save wrote)"
    if "Weights only load failed" in str(err):
        return ("holds Python objects besides tensors, and unpickling them could run code "
                "(refused)")
    first_line = (str(err).splitlines() or [""])[0][:80]
    return f"unreadable checkpoint ({type(err).__name__}: {first_line})"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint with ``weights_only=True``; a damaged file is a one-line error."""
    path = Path(path)
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: checkpoint not found") from None
    except Exception as err:  # truncated zip, not a torch file, disallowed pickle, ...
        raise CheckpointError(f"{path}: {_unreadable(path, err)}; delete it to resume from the "
                              "one before") from None
    if not isinstance(state, dict) or "step" not in state or "format" not in state:
        raise CheckpointError(f"{path}: not a nerf-edu checkpoint; move it out of checkpoints/")
    if state["format"] != FORMAT:
        raise CheckpointError(f"{path}: checkpoint format {state['format']}, this nerf-edu "
                              f"reads format {FORMAT}; train a new run (another --out)")
    if state.get("digest") != digest(state):
        raise CheckpointError(f"{path}: damaged checkpoint (its checksum does not match its "
                              "contents); delete it to resume from the one before")
    return state
