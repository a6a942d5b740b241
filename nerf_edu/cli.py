"""The ``nerf-edu`` command line (``book/architecture.md`` says what each part it calls holds).

Errors a user can fix (bad input, unknown names) are printed as one line on stderr with exit
status 2, never as a Python traceback.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path


class UserError(Exception):
    """An error whose message tells the user what to fix; the CLI prints it without traceback."""


def _cmd_bench(args: argparse.Namespace) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from nerf_edu import bench

    try:
        module = bench.load(args.topic)
    except KeyError as err:
        raise UserError(err.args[0]) from None
    report = module.run(fast=args.fast)
    print(report.table(getattr(module, "COLUMNS", None)))
    for note in report.notes:
        print(f"note: {note}")
    if args.json:
        print(f"wrote {report.to_json(args.json)}")
    if args.plot:
        module.plot(report, args.plot)
        print(f"wrote {args.plot}")
    return 0


# --------------------------------------------------------------------------------------------
# train / eval / render / scene (nerf_edu.train, nerf_edu.data)
# --------------------------------------------------------------------------------------------

#: `nerf-edu train` options that map one to one onto TrainConfig fields (None = not given).
_TRAIN_OPTIONS = {
    "scene": (str, "built-in scene name (used when --data is not given; see `scene list`)"),
    "scene_size": (int, "image size of the built-in scene in pixels"),
    "model": (str, "radiance field to train: nerf | ngp (hash grid) | voxel (dense grid) | "
                   "avatar | static (default: avatar on the built-in head or an INSTA folder, "
                   "nerf on a transforms.json folder)"),
    "steps": (int, "optimisation steps (unlimited when --max-seconds is given without it)"),
    "max_seconds": (float, "train for this many seconds (steps and periodic evaluations), "
                           "then evaluate and save"),
    "batch_rays": (int, "rays per step (with a samples budget: of the first step)"),
    "batch_samples": (int, "ngp / voxel: field samples per step; the rays per step follow "
                           "(default: 65536 on a capture with aabb_scale > 1, else off; 0 = "
                           "off)"),
    "eval_pixels": (int, "render periodic evaluations at a pixel stride that keeps at most "
                         "this many pixels per view (16384)"),
    "n_coarse": (int, "coarse samples per ray"),
    "n_fine": (int, "fine (hierarchical) samples per ray; 0 = coarse only"),
    "downscale": (float, "shrink the images by this factor"),
    "width": (int, "MLP width"),
    "depth": (int, "MLP depth"),
    "n_frequencies": (int, "positional-encoding frequencies L"),
    "lr": (float, "initial learning rate"),
    "eval_every": (int, "evaluate held-out views every N steps"),
    "eval_views": (int, "held-out views per periodic evaluation"),
    "checkpoint_every": (int, "write a checkpoint every N steps"),
    "seed": (int, "random seed"),
    "device": (str, "auto | cpu | cuda"),
    "background": (str, "white | black: colour behind RGBA images"),
    "field": (str, "ngp / voxel / avatar: JSON merged into the field config, e.g. "
                   "'{\"encoding\": {\"log2_hashmap_size\": 14}}'"),
    "step_size": (float, "ngp / voxel: marching step (default: base box diagonal / 256)"),
    "max_samples_per_ray": (int, "ngp / voxel: a ray with more samples keeps every k-th, k "
                                 "steps wide (default: 128 on a capture with aabb_scale > 1, "
                                 "else off; 0 = off)"),
    "grid_resolution": (int, "ngp / voxel: occupancy grid cells per axis (32)"),
    "grid_every": (int, "ngp / voxel: update the occupancy grid every N steps (16)"),
    "epsilon": (float, "ngp / voxel: early termination below transmittance epsilon "
                       "(0 = off, instant-ngp 1e-4)"),
}


def _user_errors():
    """The error types whose message is meant for the user (one line, exit 2): bad input,
    damaged checkpoints, a run that cannot start or continue (either trainer's
    :class:`~nerf_edu.run.result.RunError`), an unusable device."""
    from nerf_edu.data import DatasetError
    from nerf_edu.run.checkpoint import CheckpointError
    from nerf_edu.run.device import DeviceError
    from nerf_edu.run.result import RunError

    return (DatasetError, CheckpointError, RunError, DeviceError)


def _one_line_warnings() -> None:
    """Print library warnings (e.g. frames without images) as one line, not file:line noise."""
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"nerf-edu: warning: {message}", file=sys.stderr)

    warnings.showwarning = show


#: `nerf-edu train` options that only the avatar trainer has (their flags are defined in
#: main(); which trainer takes which option is read from the config dataclasses below).
_AVATAR_FLAGS = ("expression", "n_samples", "scene_frames", "eval_frames", "frames_per_step",
                 "deformation")


def _config_fields(trainer: str) -> set[str]:
    """The fields of the config dataclass of ``trainer`` ("nerf": TrainConfig, "avatar":
    AvatarConfig): what decides which `nerf-edu train` options a trainer takes."""
    import dataclasses

    if trainer == "avatar":
        from nerf_edu.avatar.config import AvatarConfig as config
    else:
        from nerf_edu.train import TrainConfig as config
    return {f.name for f in dataclasses.fields(config)}


def _options_of(trainer: str) -> tuple[str, ...]:
    """The `nerf-edu train` options (as argparse dests) that name a field of ``trainer``'s
    config, in the order of the help."""
    fields = _config_fields(trainer)
    return tuple(k for k in (*_TRAIN_OPTIONS, *_AVATAR_FLAGS) if k in fields)


#: Train options that are switches on the command line: option -> (flag when true, when false).
_SWITCHES = {"occupancy": (None, "--no-occupancy"), "strict": ("--strict", None),
             "allow_outside_paths": ("--allow-outside-paths", None),
             "random_background": ("--random-background", "--no-random-background")}


def train_command(options: dict) -> str:
    """The ``nerf-edu train`` command line of ``options`` (config field -> value, e.g. what
    differs from ``TrainConfig()``), shell-quoted: switches as their flags, dicts as JSON.

    >>> print(train_command({"model": "ngp", "field": {"encoding": {"n_levels": 4}},
    ...                      "steps": 120, "occupancy": False}))
    nerf-edu train --model ngp --field '{"encoding": {"n_levels": 4}}' --steps 120 --no-occupancy
    """
    import json
    import shlex

    words = ["nerf-edu", "train"]
    for name, value in options.items():
        if name in _SWITCHES:
            flag = _SWITCHES[name][0 if value else 1]
            words += [flag] if flag is not None and value is not None else []
        else:
            text = json.dumps(value) if isinstance(value, (dict, list)) else str(value)
            words += ["--" + name.replace("_", "-"), shlex.quote(text)]
    return " ".join(words)


def _wants_avatar(args: argparse.Namespace) -> bool:
    from nerf_edu.avatar.config import AVATAR_MODELS
    from nerf_edu.avatar.runs import is_avatar_run, is_insta_folder

    if args.model is not None:
        return args.model in AVATAR_MODELS
    if args.data is not None:
        return is_insta_folder(args.data)
    if args.resume and args.out is not None and (Path(args.out) / "config.json").is_file():
        return is_avatar_run(args.out)  # resuming: the run folder says which trainer it was
    return args.scene is None  # no arguments: the main job, the avatar on the built-in head


def _parse_field(options: dict) -> None:
    """``--field`` is JSON text on the command line: parse it in ``options`` (in place)."""
    if "field" not in options:
        return
    import json

    try:
        options["field"] = json.loads(options["field"])
    except json.JSONDecodeError as err:
        raise UserError(f"--field: not valid JSON ({err.msg} at column {err.colno}); "
                        "pass an object such as '{\"encoding\": {\"n_levels\": 8}}'"
                        ) from None


def _cmd_train_avatar(args: argparse.Namespace) -> int:
    from nerf_edu.avatar.runs import main_job

    avatar_options = _options_of("avatar")
    foreign = [k for k in _TRAIN_OPTIONS
               if k not in avatar_options and getattr(args, k) is not None]
    if foreign:
        flag = "--" + foreign[0].replace("_", "-")
        raise UserError(f"{flag}: not an option of the avatar trainer (the default without "
                        "--data or --scene); it applies to --model nerf|ngp|voxel, e.g. add "
                        "--scene shapes")
    options = {k: getattr(args, k) for k in avatar_options if getattr(args, k) is not None}
    _parse_field(options)
    if "max_seconds" in options and "steps" not in options and not args.resume:
        options["steps"] = 10**9  # the time budget decides
    if args.data is not None:
        options["data"] = args.data
    if args.allow_outside_paths:
        options["allow_outside_paths"] = True
    viewers = []  # `--view`: the viewer the trainer starts with (view_training)
    on_start = None
    if args.view:
        from nerf_edu.view.viewer import view_training

        def on_start(run) -> None:
            viewers.append(view_training(run, host=args.view_host, port=args.view_port))
    try:
        try:
            main_job(options, out=args.out, resume=args.resume, on_start=on_start)
        except BaseException:
            for viewer in viewers:
                viewer.close()
            raise
    except _user_errors() as err:
        raise UserError(str(err)) from None
    except ValueError as err:  # an option with an unusable value (AvatarConfig validation)
        name, _, rest = str(err).partition(":")
        flag = f"--{name.replace('_', '-')}" if name in options else name
        raise UserError(f"{flag}:{rest}") from None
    if viewers:
        from nerf_edu.view.viewer import keep_serving

        keep_serving(viewers[0])
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from nerf_edu.run.runs import read_run_config
    from nerf_edu.train import TrainConfig, TrainError, train
    from nerf_edu.train.models import check_model

    _one_line_warnings()
    if _wants_avatar(args):
        return _cmd_train_avatar(args)
    given = {k: getattr(args, k) for k in _options_of("nerf") if getattr(args, k) is not None}
    if "max_seconds" in given and "steps" not in given and not args.resume:
        given["steps"] = 10**9  # the time budget decides
    if args.data is not None:
        given["data"] = str(Path(args.data).resolve())
    if args.strict:
        given["strict"] = True
    if args.allow_outside_paths:
        given["allow_outside_paths"] = True
    if args.no_occupancy:
        given["occupancy"] = False
    if args.random_background is not None:
        given["random_background"] = args.random_background
    _parse_field(given)
    out = Path(args.out) if args.out else Path("runs") / (
        Path(args.data).name if args.data else given.get("scene", "shapes"))
    try:
        base = {}
        if args.resume and (out / "config.json").is_file():
            base = read_run_config(TrainConfig, out, TrainError).to_dict()
        config = TrainConfig.from_dict({**base, **given})
        check_model(config)  # a field config the field rejects, before any data is read
    except ValueError as err:  # an option with an unusable value: name it as on the command line
        name, _, rest = str(err).partition(":")
        message = f"--{name.replace('_', '-')}:{rest}" if name in given else str(err)
        raise UserError(message) from None
    print(config)
    viewer = None
    try:
        if args.view:  # the viewer in this process, on the fields being trained
            from nerf_edu.view.viewer import train_with_viewer

            result, viewer = train_with_viewer(config, out=out, resume=args.resume, log=print,
                                               host=args.view_host, port=args.view_port)
        else:
            result = train(config, out=out, resume=args.resume, log=print)
    except _user_errors() as err:
        raise UserError(str(err)) from None
    final = result.final
    if final:
        print(f"{out}: step {final['step']}, val PSNR {final['psnr']:.2f} dB, "
              f"SSIM {final['ssim']:.3f}, {final['seconds']:.1f} s of training")
    if viewer is not None:
        from nerf_edu.view.viewer import keep_serving

        keep_serving(viewer)
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from nerf_edu.view.viewer import view_run

    _one_line_warnings()
    try:
        view_run(args.run, host=args.host, port=args.port, device=args.device)
    except _user_errors() as err:
        raise UserError(str(err)) from None
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    from nerf_edu.avatar.runs import evaluate_avatar_run, is_avatar_run
    from nerf_edu.train import evaluate_run

    _one_line_warnings()
    if is_avatar_run(args.run):
        try:
            rec = evaluate_avatar_run(args.run, device=args.device)
        except _user_errors() as err:
            raise UserError(str(err)) from None
        print(f"{args.run}: step {rec['step']}, test PSNR {rec['psnr']:.2f} dB, SSIM "
              f"{rec['ssim']:.3f} over {rec['frames']} frames -> {Path(args.run) / 'metrics.json'}")
        return 0
    try:
        rec = evaluate_run(args.run, split=args.split, device=args.device)
    except _user_errors() as err:
        raise UserError(str(err)) from None
    print(f"{args.run}: step {rec['step']}, {args.split} PSNR {rec['psnr']:.2f} dB, "
          f"SSIM {rec['ssim']:.3f} over {rec['views']} views -> {Path(args.run) / 'metrics.json'}")
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    from nerf_edu.avatar.runs import is_avatar_run, render_avatar_run
    from nerf_edu.train import render_run

    _one_line_warnings()
    if args.path is not None:
        return _cmd_render_path(args)
    given = [flag for dest, flag in _PATH_FLAGS.items() if getattr(args, dest) is not None]
    if given:
        raise UserError(f"{given[0]}: only for camera-path videos; add --path orbit or --path "
                        "spiral (or drop it to render the held-out views)")
    if is_avatar_run(args.run):
        try:
            paths = render_avatar_run(args.run, reenact=args.reenact, out=args.out,
                                      device=args.device)
        except _user_errors() as err:
            raise UserError(str(err)) from None
        print(f"wrote {len(paths) - 1} images and {paths[-1].name} to {paths[-1].parent}")
        return 0
    if args.reenact is not None:
        raise UserError("--reenact: only avatar runs can be driven by a new expression sequence")
    try:
        paths = render_run(args.run, split=args.split, out=args.out, device=args.device)
    except _user_errors() as err:
        raise UserError(str(err)) from None
    print(f"wrote {len(paths)} images to {paths[0].parent if paths else args.out}")
    return 0


#: `nerf-edu render` options of camera-path videos only (dest -> flag).
_PATH_FLAGS = {"seconds": "--seconds", "fps": "--fps", "size": "--size",
               "downscale": "--downscale"}
#: Camera-path video defaults: seconds and frames per second.
_VIDEO_SECONDS, _VIDEO_FPS = 4.0, 24.0


def _video_size(text: str) -> tuple[int, int]:
    """``--size WxH``: two positive even whole numbers (H.264's 4:2:0 colour needs even)."""
    import re

    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if m is None:
        raise argparse.ArgumentTypeError(f"'{text}' is not a size WxH; write e.g. 320x240")
    w, h = int(m[1]), int(m[2])
    if w < 2 or h < 2 or w % 2 or h % 2:
        even = f"{max(2, w // 2 * 2)}x{max(2, h // 2 * 2)}"
        raise argparse.ArgumentTypeError(f"'{text}': an H.264 video needs even widths and "
                                         f"heights of at least 2 pixels; use e.g. {even}")
    return w, h


def _cmd_render_path(args: argparse.Namespace) -> int:
    """`nerf-edu render RUN --path orbit|spiral`: a camera-path video (nerf_edu.view.paths);
    an avatar run plays its test frames along the path."""
    from nerf_edu.view.paths import frame_count, render_path_video
    from nerf_edu.view.scene import open_scene

    if args.reenact is not None:
        raise UserError("--reenact: a camera-path video plays the run's own test frames; drop "
                        "--reenact with --path (or drop --path to reenact)")
    if args.size is not None and args.downscale is not None:
        raise UserError("--size and --downscale: pass one of them (--size WxH sets the "
                        "pixels, --downscale D shrinks the training camera D times)")
    if args.downscale is not None and not (math.isfinite(args.downscale) and
                                           args.downscale >= 1):
        raise UserError(f"--downscale: must be a number >= 1, got {args.downscale}; use e.g. 2")
    seconds = _VIDEO_SECONDS if args.seconds is None else args.seconds
    fps = _VIDEO_FPS if args.fps is None else args.fps
    for flag, value in (("--seconds", seconds), ("--fps", fps)):
        if not (math.isfinite(value) and value > 0):
            raise UserError(f"{flag}: must be a positive number, got {value}; use e.g. "
                            f"{ {'--seconds': 4, '--fps': 24}[flag] }")
    try:
        n = frame_count(seconds, fps)
    except ValueError as err:
        raise UserError(f"--seconds: {err}") from None
    out = Path(args.out) if args.out else Path(args.run) / "renders" / f"{args.path}.mp4"
    if out.suffix.lower() != ".mp4":
        raise UserError(f"--out: '{out}' is not an .mp4 file; with --path pass the video to "
                        "write, e.g. --out orbit.mp4")
    if out.exists():
        raise UserError(f"--out: '{out}' exists and a video is never overwritten; delete it "
                        "or pass another --out FILE.mp4")
    try:
        scene = open_scene(args.run, device=args.device)
    except _user_errors() as err:
        raise UserError(str(err)) from None
    rec = render_path_video(scene, args.path, out, seconds=seconds, fps=fps,
                            size=args.size, downscale=args.downscale)
    print(f"wrote {out}: {n} frames of {rec['width']}x{rec['height']} px at {fps:g} fps "
          f"({args.path}, {rec['seconds']:.1f} s to render)")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    """`nerf-edu export RUN --mesh FILE.ply`: marching cubes of a run's density
    (nerf_edu.view.mesh)."""
    import json

    from nerf_edu.avatar.runs import is_avatar_run
    from nerf_edu.view.mesh import MAX_RESOLUTION, MeshError, export_mesh

    _one_line_warnings()
    mesh = Path(args.mesh)
    if mesh.suffix.lower() != ".ply":
        raise UserError(f"--mesh: '{mesh}' is not a .ply file; pass the mesh to write, e.g. "
                        "--mesh mesh.ply")
    if mesh.exists():
        raise UserError(f"--mesh: '{mesh}' exists and a mesh is never overwritten; delete it "
                        "or pass another --mesh FILE.ply")
    if not 2 <= args.resolution <= MAX_RESOLUTION:
        raise UserError(f"--resolution: must be a whole number in 2..{MAX_RESOLUTION} (lattice "
                        f"points along the box's longest side), got {args.resolution}; use "
                        "e.g. 128")
    if args.threshold is not None and not (math.isfinite(args.threshold) and
                                           args.threshold > 0):
        raise UserError(f"--threshold: must be a positive density, got {args.threshold}; "
                        "use e.g. 1 (or leave it out for the default)")
    if is_avatar_run(args.run):
        raise UserError(f"export: not supported for avatar runs (their density lives in a "
                        f"deforming head's canonical space); {args.run} is one")
    try:
        rec = export_mesh(args.run, mesh, resolution=args.resolution,
                          threshold=args.threshold, device=args.device)
    except (*_user_errors(), MeshError) as err:
        raise UserError(str(err)) from None
    lattice = "x".join(str(n) for n in rec["lattice"])
    print(f"wrote {mesh}: {rec['vertices']} vertices, {rec['faces']} faces at density "
          f"{rec['threshold']:.4g} ({rec['threshold_rule']}), lattice {lattice}, "
          f"{rec['seconds']:.1f} s")
    if "chamfer" in rec:
        print(f"Chamfer distance to the scene's true surface: {rec['chamfer']:.4g} (world "
              f"units; scene box side {rec['scene_extent']:g}, lattice spacing "
              f"{rec['spacing']:.3g})")
    if args.json:
        Path(args.json).write_text(json.dumps(rec, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def _cmd_track(args: argparse.Namespace) -> int:
    from nerf_edu.track.pipeline import track_video

    _one_line_warnings()
    try:
        result = track_video(args.video, args.out, size=args.size, ict=args.ict,
                             focal=args.focal, test_frames=args.test_frames,
                             max_missing=_count_or_fraction("--max-missing", args.max_missing),
                             min_frames=args.min_frames)
    except _user_errors() as err:
        raise UserError(str(err)) from None
    print(f"{result.root}: train on it with `nerf-edu train --data {result.root}`")
    return 0


def _cmd_poses(args: argparse.Namespace) -> int:
    os.environ.setdefault("MPLBACKEND", "Agg")
    from nerf_edu.capture.poses import estimate_poses

    _one_line_warnings()
    share = _count_or_fraction("--min-registered", args.min_registered)
    if isinstance(share, int):  # "1" or "0": a fraction given without a point
        share = float(share)
    options = {"frames": args.frames, "max_image_size": args.max_image_size,
               "max_features": args.max_features, "matcher": args.matcher,
               "camera_model": args.camera_model, "min_images": args.min_images,
               "min_registered": share, "seed": args.seed}
    try:
        source = args.input
        if Path(source).is_file():  # a video: read through the tracker's frame reader
            from nerf_edu.track.video import open_frames

            try:
                source = open_frames(source, min_frames=1)
            except ImportError:
                raise UserError(f"{args.input}: reading a video needs OpenCV (pip install -e "
                                "\".[track]\" or opencv-python-headless); or pass a folder of "
                                "its frames") from None
        result = estimate_poses(source, args.out, verbose=args.verbose, log=print, **options)
    except _user_errors() as err:
        raise UserError(str(err)) from None
    except ValueError as err:  # an option with an unusable value
        name, _, rest = str(err).partition(":")
        flag = f"--{name.replace('_', '-')}" if name in options else name
        raise UserError(f"{flag}:{rest}") from None
    print(result.summary())
    print(f"{result.root}: wrote transforms.json, images/, sparse_points.ply, cameras.png; "
          f"train on it with `nerf-edu train --data {result.root} --model ngp`")
    return 0


def _count_or_fraction(flag: str, text: str) -> int | float:
    """``10%`` or ``0.1`` (a fraction, float) or ``12`` (a count, int)."""
    try:
        if text.endswith("%"):
            return float(text[:-1]) / 100
        return float(text) if "." in text else int(text)
    except ValueError:
        raise UserError(f"{flag}: '{text}' is not a count or a fraction; use e.g. 10% or "
                        "12") from None


#: Head sequences in INSTA's layout (nerf_edu.avatar), beside the transforms.json scenes.
_HEAD_SCENES = {"head": "the built-in procedural head on a random expression/pose sequence "
                        "(INSTA layout)",
                "ict-head": "the ICT-FaceKit head from --ict PATH (INSTA layout)"}


def _cmd_scene_head(args: argparse.Namespace) -> int:
    from nerf_edu.avatar import load_insta, make_head_scene, make_ict_scene

    n_test = max(1, args.frames // 5)
    if args.name == "head":
        root = make_head_scene(args.out, size=args.size, n_frames=args.frames, n_test=n_test,
                               n_val=min(5, n_test))
    else:
        ict = Path(args.ict or "../shared/data/ict_face/ict_face_model.npz")
        if not ict.is_file():
            raise UserError(f"--ict: '{ict}' not found; pass the ICT-FaceKit archive "
                            "(ict_face_model.npz)")
        root = make_ict_scene(args.out, ict, size=args.size, n_frames=args.frames,
                              n_test=n_test, n_val=min(5, n_test))
    split = load_insta(root, "train", load_depth=False, load_seg=False)
    print(f"{root}: INSTA layout, {args.frames} frames ({len(split)} train, {n_test} test), "
          f"{args.size}x{args.size} px, {len(split.triangles)} triangles")
    return 0


def _cmd_scene(args: argparse.Namespace) -> int:
    from nerf_edu.data import SCENES, load_transforms, write_scene

    if args.action == "list":
        for name, scene in SCENES.items():
            print(f"{name:10s} {scene.description}")
        for name, text in _HEAD_SCENES.items():
            print(f"{name:10s} {text}")
        return 0
    if args.name in _HEAD_SCENES and args.out:  # --size and --frames: see _check_options
        return _cmd_scene_head(args)
    if not args.name or not args.out:
        raise UserError("scene make: needs NAME and --out DIR, e.g. "
                        "`nerf-edu scene make shapes --out data/shapes`")
    if args.name not in SCENES:
        raise UserError(f"scene: unknown name '{args.name}'; use one of "
                        f"{', '.join([*SCENES, *_HEAD_SCENES])} (`nerf-edu scene list`)")
    root = write_scene(args.name, args.out, size=args.size)
    print(load_transforms(root).summary())
    return 0


# --------------------------------------------------------------------------------------------
# Option checks: every unusable option is a one-line UserError naming it and the fix
# --------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse whose errors are one line (a :class:`UserError` naming the option and the fix)
    instead of the usage text and ``SystemExit``."""

    def error(self, message: str):
        message = message.removeprefix("argument ")
        if message.startswith("unrecognized arguments:"):
            raise UserError(self._unrecognized(message))
        if "invalid choice" in message:
            raise UserError(f"{message}; use one of those")
        if ";" in message:  # a type function's message already says what to write
            raise UserError(message)
        raise UserError(f"{message}; run `{self.prog} --help` to list the options")

    def _unrecognized(self, message: str) -> str:
        import difflib

        unknown = next((w for w in message.split(":", 1)[1].split() if w.startswith("-")), "")
        options = {}  # option string -> the command that has it
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    for a in sub._actions:
                        options.update({o: f"{self.prog} {name}" for o in a.option_strings})
        near = difflib.get_close_matches(unknown.split("=")[0], list(options), n=1)
        if near:
            return (f"{message}; use {near[0]} (`{options[near[0]]} --help` lists the "
                    "options)")
        return f"{message}; run `{self.prog} COMMAND --help` to list the options"


def _whole(text: str) -> int:
    """An integer option as written in digits (``1e9`` is refused, with the digits to write)."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    hint = (f"write {int(value)}" if math.isfinite(value) and value == int(value)
            else "write an integer such as 500")
    raise argparse.ArgumentTypeError(f"'{text}' is not a whole number; {hint}")


def _real(text: str) -> float:
    """A number option (``nan`` and ``inf`` parse; the configs refuse them by name)."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"'{text}' is not a number; write one such as "
                                         "0.01") from None


#: `nerf-edu train` flags that only the NeRF trainer (nerf / ngp / voxel) reads, and options
#: that only the avatar trainer reads: given to the other trainer they would be ignored.
_NERF_ONLY_FLAGS = {"strict": "--strict", "no_occupancy": "--no-occupancy",
                    "random_background": "--random-background"}


def _check_folder_option(flag: str, path: str | None) -> None:
    if path is not None and Path(path).exists() and not Path(path).is_dir():
        raise UserError(f"{flag}: '{path}' is a file, not a folder; pass a folder (it is "
                        "created when missing)")


def _check_options(args: argparse.Namespace) -> None:
    """Refuse options that cannot work before a command starts (nothing is read or written
    yet): an --out that is a file, --data that is neither a folder nor a JSON file, options of
    the other trainer, a --reenact folder that is not INSTA, scene sizes out of range."""
    from nerf_edu.run.config import MAX_SCENE_SIZE

    if args.command == "train":
        _check_folder_option("--out", args.out)
        if args.data is not None and Path(args.data).is_file() and \
                Path(args.data).suffix != ".json":
            raise UserError(f"--data: '{args.data}' is a file, not a dataset folder; point "
                            "--data at the folder that holds transforms.json (or the INSTA "
                            "files)")
        if _wants_avatar(args):
            given = [flag for k, flag in _NERF_ONLY_FLAGS.items()
                     if getattr(args, k) not in (None, False)]
            if given:
                raise UserError(f"{given[0]}: not an option of the avatar trainer (INSTA "
                                "folders, the built-in head); drop it")
        else:
            nerf = _config_fields("nerf")
            given = [k for k in _options_of("avatar")
                     if k not in nerf and getattr(args, k) is not None]
            if given:
                flag = "--" + given[0].replace("_", "-")
                raise UserError(f"{flag}: an option of the avatar trainer only (--data "
                                "INSTA_DIR, or no --data/--scene); drop it for --model "
                                "nerf|ngp|voxel")
    elif args.command == "render":
        if args.path is None:  # with --path, --out is the video file
            _check_folder_option("--out", args.out)
        if args.reenact is not None:
            from nerf_edu.avatar.runs import is_avatar_run, is_insta_folder

            if not is_insta_folder(args.reenact):
                raise UserError(f"--reenact: '{args.reenact}' is not an INSTA folder (no "
                                "transforms_train.json and canonical.obj); pass one, e.g. "
                                "written by `nerf-edu scene make head --out DIR`")
            if (Path(args.run) / "config.json").is_file() and not is_avatar_run(args.run):
                raise UserError(f"--reenact: {args.run} is not an avatar run; only avatar "
                                "runs can be driven by a new expression sequence: drop "
                                "--reenact, or pass a run trained on an INSTA folder")
    elif args.command == "scene" and args.action == "make":
        _check_folder_option("--out", args.out)
        if args.out is not None and Path(args.out).is_dir() and any(Path(args.out).iterdir()):
            raise UserError(f"--out: '{args.out}' is not empty and `scene make` writes a whole "
                            "dataset into it; pass a new or empty folder")
        if not 1 <= args.size <= MAX_SCENE_SIZE:
            raise UserError(f"--size: must be a whole number of pixels in 1..{MAX_SCENE_SIZE}, "
                            f"got {args.size}; use e.g. 64")
        if args.name in _HEAD_SCENES and args.frames < 3:
            raise UserError(f"--frames: need at least 3 frames (train, val, test), got "
                            f"{args.frames}; use e.g. 100")


def build_parser() -> argparse.ArgumentParser:
    from nerf_edu import __version__, bench

    parser = _Parser(
        prog="nerf-edu", description="nerf-edu: volume rendering from first principles."
    )
    parser.add_argument("--version", action="version", version=f"nerf-edu {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p_bench = sub.add_parser(
        "bench",
        help="run a benchmark and write its records",
        description="Topics: " + "; ".join(f"{k} — {v}" for k, v in bench.TOPICS.items()),
    )
    p_bench.add_argument("topic", help=f"one of: {', '.join(bench.TOPICS)}")
    p_bench.add_argument("--json", metavar="F", help="write the records as JSON to F")
    p_bench.add_argument("--plot", metavar="F", help="write the matching PNG to F")
    p_bench.add_argument(
        "--fast", action="store_true", help="the quick size used by CI (same code path)"
    )
    p_bench.set_defaults(func=_cmd_bench)

    p_train = sub.add_parser("train", help="train a radiance field on a dataset or built-in scene")
    p_train.add_argument("--data", metavar="DIR", help="a transforms.json dataset folder")
    p_train.add_argument("--out", metavar="DIR", help="run folder (default runs/NAME)")
    p_train.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p_train.add_argument("--strict", action="store_true",
                         help="frames whose image is missing are an error, not a warning")
    p_train.add_argument("--allow-outside-paths", action="store_true",
                         help="read images whose file_path points outside the dataset folder")
    p_train.add_argument("--no-occupancy", action="store_true",
                         help="ngp / voxel: march every step, skip no empty cell")
    p_train.add_argument("--random-background", action=argparse.BooleanOptionalAction,
                         default=None, help="train on a random background colour per ray "
                         "(default: on for ngp / voxel when the images have alpha)")
    for name, (kind, text) in _TRAIN_OPTIONS.items():
        p_train.add_argument("--" + name.replace("_", "-"), dest=name, help=text,
                             type={int: _whole, float: _real}.get(kind, kind))
    p_train.add_argument("--expression", choices=("mouth", "everywhere", "none"),
                         help="avatar: where the expression code is fed (mouth = INSTA)")
    p_train.add_argument("--n-samples", dest="n_samples", type=_whole,
                         help="avatar: samples per ray before the mesh-distance skip")
    p_train.add_argument("--scene-frames", dest="scene_frames", type=_whole,
                         help="avatar: frames of the built-in head sequence")
    p_train.add_argument("--eval-frames", dest="eval_frames", type=_whole,
                         help="avatar: test frames scored at each periodic evaluation, evenly "
                              "spaced (0 = all; the final evaluation scores all)")
    p_train.add_argument("--frames-per-step", dest="frames_per_step", type=_whole,
                         help="avatar: random training frames each step draws its rays from")
    p_train.add_argument("--deformation", choices=("affine", "insta"),
                         help="avatar: the map into the canonical space, through the nearest "
                              "triangle's affine frame or INSTA's blend of its neighbours' "
                              "similarity frames")
    p_train.add_argument("--view", action="store_true",
                         help="open the live viewer on the fields being trained (this "
                              "process; see `nerf-edu view`)")
    p_train.add_argument("--view-port", dest="view_port", type=_whole, default=8080,
                         help="--view: the viewer's port (8080; the next free one if taken)")
    p_train.add_argument("--view-host", dest="view_host", default="127.0.0.1",
                         help="--view: the address to serve on (127.0.0.1; 0.0.0.0 for every "
                              "interface)")
    p_train.set_defaults(func=_cmd_train)

    p_view = sub.add_parser(
        "view", help="look at a run (trained or training) in the browser",
        description="Serves a live viewer (viser) of a run folder's newest checkpoint: orbit, "
                    "pan and zoom with the mouse; the view renders coarse while the camera "
                    "moves and refines to the full canvas when it rests. A run that another "
                    "process is training is reloaded at each new checkpoint, with one torch "
                    "thread at a low priority.")
    p_view.add_argument("run", metavar="RUN", help="a run folder written by `nerf-edu train`")
    p_view.add_argument("--port", type=_whole, default=8080,
                        help="port to serve on (8080; the next free one if taken)")
    p_view.add_argument("--host", default="127.0.0.1",
                        help="address to serve on (127.0.0.1; 0.0.0.0 for every interface)")
    p_view.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p_view.set_defaults(func=_cmd_view)

    for name, func, text in (("eval", _cmd_eval, "metrics of a run on held-out views"),
                             ("render", _cmd_render, "images of a run's held-out views, or a "
                                                       "camera-path video (--path)")):
        p = sub.add_parser(name, help=text)
        p.add_argument("run", metavar="RUN", help="a run folder written by `nerf-edu train`")
        p.add_argument("--split", default="test", choices=("train", "val", "test"))
        p.add_argument("--device", default="auto", help="auto | cpu | cuda")
        if name == "render":
            p.add_argument("--out", metavar="DIR", help="image folder (default "
                           "RUN/renders/SPLIT); with --path the video file (default "
                           "RUN/renders/PATH.mp4, never overwritten)")
            p.add_argument("--reenact", metavar="EXPR_DIR",
                           help="avatar runs: drive the avatar with the tracked meshes and "
                                "expressions of this INSTA folder")
            p.add_argument("--path", choices=("orbit", "spiral"),
                           help="render a camera-path video (H.264 mp4) instead of the "
                                "held-out views: orbit (a circle about the scene centre at the "
                                "training cameras' mean distance and elevation) or spiral "
                                "(LLFF's spiral about the mean training camera)")
            p.add_argument("--seconds", type=_real,
                           help=f"--path: length of the video ({_VIDEO_SECONDS:g})")
            p.add_argument("--fps", type=_real,
                           help=f"--path: frames per second ({_VIDEO_FPS:g}); seconds x fps "
                                "frames are rendered")
            p.add_argument("--size", type=_video_size, metavar="WxH",
                           help="--path: video size in pixels, even (default: the training "
                                "images' size)")
            p.add_argument("--downscale", type=_real, metavar="D",
                           help="--path: shrink the training images' size D times")
        p.set_defaults(func=func)

    p_export = sub.add_parser(
        "export", help="a mesh of a run's density (marching cubes, PLY with vertex colours)",
        description="Samples a NeRF, ngp or voxel run's density on a lattice over its scene "
                    "box (ngp / voxel: the occupied cells of its occupancy grid), extracts the "
                    "iso-surface at a density threshold with marching cubes, colours each "
                    "vertex with the radiance seen from outside, and writes a binary PLY. On "
                    "a built-in scene it also prints the Chamfer distance to the true surface.")
    p_export.add_argument("run", metavar="RUN", help="a run folder written by `nerf-edu train`")
    p_export.add_argument("--mesh", metavar="FILE.ply", required=True,
                          help="the PLY file to write (never overwritten)")
    p_export.add_argument("--resolution", type=_whole, default=128,
                          help="lattice points along the box's longest side (128, as "
                               "instant-ngp)")
    p_export.add_argument("--threshold", type=_real, metavar="SIGMA",
                          help="density of the surface (default: instant-ngp's 2.5 per unit "
                               "of its unit cube, i.e. 2.5 / side of the base box)")
    p_export.add_argument("--json", metavar="F", help="write the mesh's numbers as JSON to F")
    p_export.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p_export.set_defaults(func=_cmd_export)

    p_track = sub.add_parser(
        "track", help="track a face in a video and write an INSTA folder for the avatar",
        description="Finds the face in every frame (mediapipe), crops one steady square around "
                    "the head, fits the ICT face model (focal length, pose per frame, one "
                    "identity, expressions per frame), mattes the head and writes an INSTA "
                    "folder that `nerf-edu train --data DIR` trains on.")
    p_track.add_argument("video", metavar="VIDEO", help="a video file or a folder of frames")
    p_track.add_argument("--out", metavar="DIR", required=True,
                         help="the INSTA folder to write (must not exist or be empty)")
    p_track.add_argument("--size", type=_whole, default=512,
                         help="output pixels per side (512; 256 for training on a CPU)")
    p_track.add_argument("--ict", metavar="PATH",
                         help="the ICT face model: ICT-FaceKit's FaceXModel folder or a packed "
                              "ict_face_full.npz (default $NERF_EDU_ICT, else "
                              "../shared/data/ict_face/ict_face_full.npz)")
    p_track.add_argument("--focal", type=_real,
                         help="the camera's focal length in pixels of the video (default: "
                              "estimated)")
    p_track.add_argument("--test-frames", default="15%",
                         help="the last frames held out for testing: a share (15%%) or a count")
    p_track.add_argument("--max-missing", default="10%",
                         help="frames without a face that may be skipped: a share (10%%) or a "
                              "count; more is an error")
    p_track.add_argument("--min-frames", type=_whole, default=10,
                         help="fewest frames with a face (10)")
    p_track.set_defaults(func=_cmd_track)

    p_poses = sub.add_parser(
        "poses", help="camera poses of your own photos or video (COLMAP) as a transforms.json",
        description="Structure from motion with COLMAP (pycolmap, the capture extra: pip "
                    "install -e \".[capture]\"): copies the photos (or the sharpest frame of "
                    "each of --frames time windows of a video) into DIR/images, matches SIFT "
                    "features, registers the images with one shared camera, and writes "
                    "DIR/transforms.json (instant-ngp form, cameras ~4 units around the "
                    "centre, z up, held-out views listed) that `nerf-edu train --data DIR` "
                    "trains on, with DIR/cameras.png and DIR/sparse_points.ply. Nothing is "
                    "written when it fails.")
    p_poses.add_argument("input", metavar="IMAGES_OR_VIDEO",
                         help="a folder of photos (one camera, one size) or a video file")
    p_poses.add_argument("--out", metavar="DIR", required=True,
                         help="the dataset folder to write (must not exist or be empty)")
    p_poses.add_argument("--frames", type=_whole, default=100,
                         help="video: frames to take, the sharpest of each equal time window "
                              "(100)")
    p_poses.add_argument("--max-image-size", dest="max_image_size", type=_whole, default=1600,
                         help="SIFT runs on images shrunk to this long side in pixels (1600; "
                              "smaller is faster)")
    p_poses.add_argument("--max-features", dest="max_features", type=_whole, default=8192,
                         help="SIFT features per image (8192)")
    p_poses.add_argument("--matcher", choices=("auto", "exhaustive", "sequential"),
                         default="auto", help="pairs to match: every pair, or neighbours in "
                              "name (time) order plus key images (auto: every pair up to 100 "
                              "photos or 40 video frames)")
    p_poses.add_argument("--camera-model", dest="camera_model", default="OPENCV",
                         choices=("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL",
                                  "RADIAL"),
                         help="COLMAP's camera model, shared by all images (OPENCV: fx fy cx "
                              "cy k1 k2 p1 p2)")
    p_poses.add_argument("--min-images", dest="min_images", type=_whole, default=3,
                         help="fewest images to start with (3)")
    p_poses.add_argument("--min-registered", dest="min_registered", default="50%",
                         help="share of the images that must be registered, else it is an "
                              "error (50%%)")
    p_poses.add_argument("--seed", type=_whole, default=0, help="COLMAP's random seed (0)")
    p_poses.add_argument("--verbose", action="store_true", help="show COLMAP's log")
    p_poses.set_defaults(func=_cmd_poses)

    p_scene = sub.add_parser("scene", help="list or write the built-in scenes")
    p_scene.add_argument("action", choices=("list", "make"))
    p_scene.add_argument("name", nargs="?", help="scene name (for make)")
    p_scene.add_argument("--out", metavar="DIR", help="folder to write (for make)")
    p_scene.add_argument("--size", type=_whole, default=64, help="image size in pixels (64)")
    p_scene.add_argument("--frames", type=_whole, default=100,
                         help="head / ict-head: frames of the sequence (100; last 20%% = test)")
    p_scene.add_argument("--ict", metavar="PATH",
                         help="ict-head: the ICT-FaceKit archive ict_face_model.npz "
                              "(default ../shared/data/ict_face/ict_face_model.npz)")
    p_scene.set_defaults(func=_cmd_scene)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        _check_options(args)
    except UserError as err:
        print(f"nerf-edu: error: {err}", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except UserError as err:
        print(f"nerf-edu: error: {err}", file=sys.stderr)
        return 2
    except (RuntimeError, MemoryError) as err:  # out of memory outside a training step
        from nerf_edu.run.runs import is_out_of_memory

        if not is_out_of_memory(err):
            raise
        first = (str(err).splitlines() or [type(err).__name__])[0][:120]
        print(f"nerf-edu: error: out of memory ({first}); finished files and checkpoints are "
              "kept; use smaller images or batches, or another --device", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        resume = " (the last checkpoint is kept: continue with --resume)" \
            if args.command == "train" else ""
        print(f"nerf-edu: interrupted{resume}", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
