"""Avatar runs on disk: the main job, and `nerf-edu eval` / `render` (with ``--reenact``) of a
run folder written by :func:`nerf_edu.avatar.train.train_avatar`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from nerf_edu.avatar.config import (
    AVATAR_MODELS,
    DATA_SECONDS,
    RESUMABLE,
    AvatarConfig,
    AvatarError,
)
from nerf_edu.avatar.frames import FrameStore
from nerf_edu.avatar.insta import InstaFrames, open_insta
from nerf_edu.avatar.train import (
    AvatarResult,
    AvatarTraining,
    FrameRenders,
    build_field,
    evaluate_avatar,
    load_avatar_data,
    render_frame,
    store_options,
    train_avatar,
    trivial_baselines,
)
from nerf_edu.instrument import progress, record
from nerf_edu.run.device import resolve_device
from nerf_edu.run.runs import open_run, read_metrics, read_run_config, restore, write_metrics

__all__ = ["evaluate_avatar_run", "is_avatar_run", "is_insta_folder", "load_avatar_run",
           "main_job", "render_avatar_run", "summary"]


def load_avatar_run(run_dir: str | Path, device: str = "auto"):
    """``(config, field, data, state)`` of a run folder, from its newest checkpoint; ``data``
    an :class:`~nerf_edu.avatar.train.AvatarData` whose frames are read on use."""
    dev = resolve_device(device)
    config, ckpt, state = open_run(run_dir, AvatarConfig, resumable=RESUMABLE,
                                   error=AvatarError, device=dev)
    data = load_avatar_data(config, dev)
    field = build_field(config, data)
    restore(state, ckpt, {"field": field})
    return config, field.to(dev).eval(), data, state


def evaluate_avatar_run(run_dir: str | Path, device: str = "auto",
                        show_progress: bool = True) -> dict:
    """PSNR / SSIM of a run's newest checkpoint on every test frame (batched, with a progress
    bar); the record is appended to ``RUN/metrics.json`` and returned."""
    run_dir = Path(run_dir)
    config, field, data, state = load_avatar_run(run_dir, device)
    ev = evaluate_avatar(field, data.test, show_progress=show_progress)
    stats = data.test.stats
    rec = record(config.method, seconds=float(state["train_seconds"]), psnr=ev["psnr"],
                 ssim=ev["ssim"], step=int(state["step"]), split="test", frames=ev["frames"],
                 eval_seconds=ev["seconds"],
                 dropped_fraction=1.0 - stats["kept"] / max(stats["samples"], 1),
                 evaluation="eval")
    write_metrics(run_dir, AvatarTraining.report_name, read_metrics(run_dir) + [rec])
    return rec


def render_avatar_run(run_dir: str | Path, *, reenact: str | Path | None = None,
                      out: str | Path | None = None, device: str = "auto",
                      show_progress: bool = True, fps: int = 10) -> list[Path]:
    """Ground truth | prediction | error side by side for every test frame, as PNGs and an
    animated GIF (imageio), in ``out`` (default ``RUN/renders/test``).

    ``reenact``: an INSTA folder with another expression-and-pose sequence (tracked meshes,
    expression coefficients, images if any), e.g. written by
    :func:`nerf_edu.avatar.scene.make_head_scene` with another seed: the avatar is driven by
    its meshes and expressions (all its frames, in order), default ``RUN/renders/reenact``."""
    run_dir = Path(run_dir)
    config, field, data, _ = load_avatar_run(run_dir, device)
    if reenact is None:
        store, name = data.test, "test"
    else:
        frames = _reenact_frames(Path(reenact), data.train.frames)
        store = FrameStore(frames, **{**store_options(config, data.test.device),
                                      "cache_mb": 256.0})
        name = "reenact"
    folder = Path(out) if out is not None else run_dir / "renders" / name
    renders = FrameRenders(folder, name, store)
    for j in progress(range(len(store)), desc=f"rendering ({name})",
                      disable=not show_progress):
        renders(j, render_frame(field, store, j)[0])
    return renders.close(fps)


def _reenact_frames(root: Path, train: InstaFrames) -> InstaFrames:
    """All frames of the INSTA folder ``root`` (train, val and test, in frame order), mapped
    through the avatar's canonical mesh; its meshes must have the avatar's topology."""
    parts = [open_insta(root, s, load_seg=False, load_depth=False)
             for s in ("train", "val", "test")]
    if parts[0].triangles.shape != train.triangles.shape or not np.array_equal(
            parts[0].triangles, train.triangles):
        raise AvatarError(f"{root}: its meshes do not share the avatar's topology "
                          f"({len(parts[0].triangles)} vs {len(train.triangles)} triangles); "
                          "reenact with a sequence of the same head model")
    frames = InstaFrames.concat(parts, "reenact")
    return frames.subset(range(len(frames)), canonical=train.canonical)


def summary(result: AvatarResult) -> dict[str, Any]:
    """The numbers the CLI prints at the end of a run."""
    return {"psnr": result.final.get("psnr"), "ssim": result.final.get("ssim"),
            "seconds": result.train_seconds,
            "dropped": result.final.get("dropped_fraction")}


def is_insta_folder(path: str | Path) -> bool:
    """True when ``path`` looks like an INSTA folder (``transforms_train.json`` beside
    ``canonical.obj``, or frames with a ``mesh_path``): what `nerf-edu train --data DIR` uses to
    pick the avatar trainer."""
    p = Path(path)
    if not (p / "transforms_train.json").is_file():
        return False
    if (p / "canonical.obj").is_file():
        return True
    try:  # canonical.obj missing: the frames still say INSTA (open_insta then names the file)
        frames = json.loads((p / "transforms_train.json").read_text()).get("frames")
        return isinstance(frames, list) and bool(frames) and "mesh_path" in frames[0]
    except (OSError, ValueError, AttributeError, TypeError):
        return False


def is_avatar_run(run_dir: str | Path) -> bool:
    """True when ``RUN/config.json`` is an :class:`AvatarConfig` (what `nerf-edu eval` and
    `nerf-edu render` use to pick the avatar functions)."""
    path = Path(run_dir) / "config.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(data, dict) and data.get("model") in AVATAR_MODELS and "threshold" in data


def main_job(options: dict | None = None, *, out: str | Path | None = None,
             resume: bool = False, log=print, show_progress: bool = True,
             on_start=None) -> AvatarResult:
    """`nerf-edu train` for avatars: build the :class:`AvatarConfig` from ``options`` (the
    given command-line options, on top of ``RUN/config.json`` when resuming), train, then
    write the test-frame renders (PNGs + GIF) into ``RUN/renders/test``. ``out`` defaults to
    ``runs/avatar`` (built-in head) or ``runs/NAME`` (``options["data"]``); ``on_start``: see
    :func:`~nerf_edu.avatar.train.train_avatar`."""
    options = dict(options or {})
    if options.get("data") is not None:
        options["data"] = str(Path(options["data"]).resolve())
    run = Path(out) if out is not None else Path("runs") / (
        Path(options["data"]).name if options.get("data") else "avatar")
    base = {}
    if resume and (run / "config.json").is_file():
        base = read_run_config(AvatarConfig, run, AvatarError).to_dict()
    if options.get("data") is not None and not resume and \
            not {"steps", "max_seconds"} & set(options):
        options.update(max_seconds=DATA_SECONDS, steps=10**9)  # a capture: the time decides
    config = AvatarConfig.from_dict({**base, **options})
    log(f"AvatarConfig({', '.join(f'{k}={v!r}' for k, v in config.to_dict().items())})")
    result = train_avatar(config, out=run, resume=resume, log=log, show_progress=show_progress,
                          on_start=on_start)
    paths = result.renders or render_avatar_run(run, device=config.device,
                                                show_progress=show_progress)
    final = result.final
    if final:
        # what the avatar must beat, in the final record: images that need no model
        final.update(trivial_baselines(result.data.train, result.data.test))
        write_metrics(run, AvatarTraining.report_name, result.history)
        log(f"{run}: step {final['step']}, test PSNR {final['psnr']:.2f} dB "
            f"({final['psnr_mask']:.2f} dB inside the matte), SSIM {final['ssim']:.3f} over "
            f"{final['frames']} test frames, {result.train_seconds:.1f} s of training, first "
            f"step after "
            f"{result.first_step_seconds:.1f} s ({final['dropped_fraction']:.1%} of samples "
            f"skipped: far from the mesh or hidden behind it); renders in {paths[-1].parent}")
        log(f"{run}: without a model, the last training frame scores "
            f"{final['baseline_last_psnr']:.2f} dB, the mean training frame "
            f"{final['baseline_mean_psnr']:.2f} dB on the same test frames")
    return result
