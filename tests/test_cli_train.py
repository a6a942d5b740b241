"""The train / eval / render / scene subcommands; user errors are one line, exit 2, no traceback."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from nerf_edu.cli import main

TINY = ["--scene", "sphere", "--scene-size", "12", "--width", "16", "--n-coarse", "6",
        "--n-fine", "6", "--batch-rays", "64", "--eval-views", "1", "--device", "cpu"]


def _one_line_error(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_scene_list_and_make(tmp_path, capsys):
    assert main(["scene", "list"]) == 0
    assert "shapes" in capsys.readouterr().out
    assert main(["scene", "make", "sphere", "--out", str(tmp_path / "s"), "--size", "10"]) == 0
    assert "blender form" in capsys.readouterr().out
    assert (tmp_path / "s" / "transforms_train.json").is_file()


def test_train_eval_render(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("NERF_EDU_CACHE", str(tmp_path / "cache"))
    run = str(tmp_path / "run")
    assert main(["train", *TINY, "--steps", "3", "--eval-every", "3", "--out", run]) == 0
    assert "val PSNR" in capsys.readouterr().out
    assert main(["train", "--out", run, "--resume", "--steps", "5"]) == 0
    records = json.loads((tmp_path / "run" / "metrics.json").read_text())["records"]
    assert [r["step"] for r in records] == [3, 5]
    assert main(["eval", run, "--device", "cpu"]) == 0
    assert "test PSNR" in capsys.readouterr().out
    assert main(["render", run, "--device", "cpu"]) == 0
    assert (tmp_path / "run" / "renders" / "test" / "test_000.png").is_file()


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["train", "--steps", "0"], "--steps: must be a positive integer"),
        (["train", "--model", "siren"], "--model: 'siren' is not available"),
        (["train", "--data", "/nonexistent/dir"], "no such folder"),
        (["train", "--scene", "nope"], "unknown name 'nope'"),
        (["train", "--scene", "shapes", "--downscale", "0.5"],
         "--downscale: must be a number >= 1"),
        (["train", "--downscale", "2"], "--downscale: not an option of the avatar trainer"),
        (["eval", "/nonexistent/run"], "not a run folder"),
        (["render", "/nonexistent/run"], "not a run folder"),
        (["scene", "make", "nope", "--out", "x"], "unknown name 'nope'"),
        (["scene", "make", "sphere"], "needs NAME and --out DIR"),
    ],
)
def test_user_errors_are_one_line(capsys, argv, needle):
    assert needle in _one_line_error(capsys, argv)


def test_bad_dataset_and_strict(tmp_path, capsys):
    root = tmp_path / "d"
    root.mkdir()
    (root / "transforms.json").write_text('{"camera_angle_x": 0.7, "frames": [{"file_path": '
                                          '"a", "transform_matrix": [[1, 0], [0, 1]]}]}')
    err = _one_line_error(capsys, ["train", "--data", str(root), "--out", str(tmp_path / "r")])
    assert "transforms.json: frames[0].transform_matrix: shape [2, 2]" in err
    # a run folder that exists is not overwritten
    (tmp_path / "r2").mkdir()
    (tmp_path / "r2" / "config.json").write_text("{}")
    err = _one_line_error(capsys, ["train", *TINY, "--out", str(tmp_path / "r2")])
    assert "already holds a run" in err and (tmp_path / "r2" / "config.json").read_text() == "{}"


def test_strict_missing_images_subprocess(tmp_path):
    """The real console path: one line on stderr, exit status 2, no traceback."""
    from nerf_edu.data import write_scene

    root = write_scene("sphere", tmp_path / "s", size=8, n_train=3, n_val=1, n_test=1)
    (root / "train" / "r_1.png").unlink()
    proc = subprocess.run(
        [sys.executable, "-m", "nerf_edu.cli", "train", "--data", str(root), "--strict",
         "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert "train/r_1" in lines[0] and "strict" in lines[0]


def test_scene_make_never_writes_into_a_folder_that_holds_files(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "transforms.json").write_text("my own dataset\n")
    err = _one_line_error(capsys, ["scene", "make", "sphere", "--out", str(out), "--size", "8"])
    assert "is not empty" in err and "pass a new or empty folder" in err
    assert [p.name for p in out.iterdir()] == ["transforms.json"]
    assert (out / "transforms.json").read_text() == "my own dataset\n"


def test_train_options_are_config_fields_and_trainers_are_read_from_them():
    """Which trainer takes which `nerf-edu train` option comes from the config dataclasses, not
    from hand-kept lists: every option names a field of TrainConfig or AvatarConfig, and each
    trainer takes exactly the options that name one of its fields."""
    import dataclasses

    from nerf_edu import cli
    from nerf_edu.avatar.config import AvatarConfig
    from nerf_edu.train import TrainConfig

    nerf = {f.name for f in dataclasses.fields(TrainConfig)}
    avatar = {f.name for f in dataclasses.fields(AvatarConfig)}
    options = set(cli._TRAIN_OPTIONS) | set(cli._AVATAR_FLAGS)
    assert options <= nerf | avatar, sorted(options - nerf - avatar)
    assert set(cli._options_of("nerf")) == options & nerf
    assert set(cli._options_of("avatar")) == options & avatar
    assert {"expression", "frames_per_step"} <= set(cli._options_of("avatar")) - nerf
    assert {"batch_samples"} <= set(cli._options_of("nerf")) - avatar
    assert "max_seconds" in set(cli._options_of("nerf")) & set(cli._options_of("avatar"))


def test_train_command_parses_back_to_its_options():
    """cli.train_command writes what `nerf-edu train` reads: the parser gives back every option
    (switches through their flags, the field as JSON, a quoted value as itself)."""
    import shlex

    from nerf_edu.cli import build_parser, train_command

    options = {"model": "ngp", "field": {"encoding": {"otype": "Frequency", "n_frequencies": 8}},
               "steps": 120, "lr": 0.002, "occupancy": False, "random_background": False,
               "strict": True, "scene": "sphere"}
    words = shlex.split(train_command(options))
    assert words[:2] == ["nerf-edu", "train"]
    args = build_parser().parse_args(words[1:])
    assert json.loads(args.field) == options["field"]
    assert (args.model, args.steps, args.lr, args.scene) == ("ngp", 120, 0.002, "sphere")
    assert args.no_occupancy and args.random_background is False and args.strict
    assert train_command({"occupancy": True, "random_background": None}) == "nerf-edu train"


def test_field_json_reaches_the_avatar_trainer(monkeypatch, capsys):
    """`--field` is JSON for the avatar trainer as for the others; bad JSON is one line."""
    from nerf_edu.avatar import runs

    seen = {}
    monkeypatch.setattr(runs, "main_job", lambda options, **_: seen.update(options))
    assert main(["train", "--field", '{"encoding": {"n_levels": 4}}', "--steps", "1"]) == 0
    assert seen["field"] == {"encoding": {"n_levels": 4}}
    assert "--field: not valid JSON" in _one_line_error(capsys, ["train", "--field", "{oops"])
