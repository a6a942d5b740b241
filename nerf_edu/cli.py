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
    try:
        main_job(options, out=args.out, resume=args.resume)
    except _user_errors() as err:
        raise UserError(str(err)) from None
    except ValueError as err:  # an option with an unusable value (AvatarConfig validation)
        name, _, rest = str(err).partition(":")
        flag = f"--{name.replace('_', '-')}" if name in options else name
        raise UserError(f"{flag}:{rest}") from None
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
    try:
        result = train(config, out=out, resume=args.resume, log=print)
    except _user_errors() as err:
        raise UserError(str(err)) from None
    final = result.final
    if final:
        print(f"{out}: step {final['step']}, val PSNR {final['psnr']:.2f} dB, "
              f"SSIM {final['ssim']:.3f}, {final['seconds']:.1f} s of training")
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
    p_train.set_defaults(func=_cmd_train)

    for name, func, text in (("eval", _cmd_eval, "metrics of a run on held-out views"),
                             ("render", _cmd_render, "images of a run's held-out views")):
        p = sub.add_parser(name, help=text)
        p.add_argument("run", metavar="RUN", help="a run folder written by `nerf-edu train`")
        p.add_argument("--split", default="test", choices=("train", "val", "test"))
        p.add_argument("--device", default="auto", help="auto | cpu | cuda")
        if name == "render":
            p.add_argument("--out", metavar="DIR", help="image folder (default RUN/renders/SPLIT)")
            p.add_argument("--reenact", metavar="EXPR_DIR",
                           help="avatar runs: drive the avatar with the tracked meshes and "
                                "expressions of this INSTA folder")
        p.set_defaults(func=func)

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
