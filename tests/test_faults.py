"""Faults a long training run meets, for both trainers (nerf_edu.run.runs):

* SIGKILL at several points — inside a step, while a checkpoint is written, during evaluation,
  while a render is written, at a random instant — then ``--resume``: only complete checkpoints
  under real names, and the resumed run's metrics and weights equal an uninterrupted run's bit
  for bit (CPU);
* damaged, truncated, foreign (other model, other trainer, other config) checkpoints and a
  damaged config.json: a one-line error, and not one byte of the run folder changes;
* determinism for a seed; NaN / inf in the loss or a gradient; out of memory in a step.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from nerf_edu.cli import main
from nerf_edu.run.checkpoint import list_checkpoints, save_checkpoint
from nerf_edu.run.runs import lock_run_dir
from nerf_edu.train import REGISTRY, TrainConfig, TrainError, load_checkpoint, train

HERE = Path(__file__).resolve().parent
DRIVER = HERE / "fault_driver.py"

#: A NeRF run of 12 steps: evaluation every 4 (one view), a checkpoint every 4.
NERF = ["train", "--model", "nerf", "--scene", "sphere", "--scene-size", "12", "--width", "16",
        "--depth", "2", "--n-coarse", "8", "--n-fine", "8", "--batch-rays", "64",
        "--eval-views", "1", "--steps", "12", "--eval-every", "4", "--checkpoint-every", "4",
        "--device", "cpu"]
NGP = ["train", "--model", "ngp", "--scene", "sphere", "--scene-size", "12", "--batch-rays",
       "64", "--eval-views", "1", "--steps", "12", "--eval-every", "4", "--checkpoint-every",
       "4", "--grid-every", "2", "--field", '{"encoding": {"log2_hashmap_size": 10}}',
       "--device", "cpu"]
#: The avatar main job at its smallest: 16 px, 12 frames (the last 2 are the test split), 8 steps.
AVATAR = ["train", "--scene-size", "16", "--scene-frames", "12", "--steps", "8",
          "--eval-every", "4", "--checkpoint-every", "4", "--batch-rays", "64",
          "--n-samples", "12", "--device", "cpu"]
#: Metric fields that must agree bit for bit (not the clocks).
SAME = ("step", "psnr", "ssim", "loss", "samples", "split")


def _cli(argv: list[str], *, fault: tuple[str, int] | None = None, check: bool = True):
    """Run nerf-edu in a fresh process (optionally with a kill point); returns the process."""
    cmd = [sys.executable, str(DRIVER), *(map(str, fault)), "--", *argv] if fault else \
        [sys.executable, "-m", "nerf_edu.cli", *argv]
    env = {**os.environ, "PYTHONPATH": str(HERE.parent), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    if check and fault is None:
        assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


def _metrics(run: Path) -> list[tuple]:
    records = json.loads((run / "metrics.json").read_text())["records"]
    return [tuple(r.get(k) for k in SAME) for r in records if r.get("evaluation") != "eval"]


def _weights(run: Path) -> dict:
    state = load_checkpoint(list_checkpoints(run / "checkpoints")[-1])
    return state["modules"]


def _assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].keys() == b[name].keys()
        for key in a[name]:
            assert torch.equal(a[name][key], b[name][key]), f"{name}.{key}"


def _assert_complete(run: Path) -> None:
    """Every checkpoint under a real name loads; half-written files only under temp names."""
    for path in list_checkpoints(run / "checkpoints"):
        load_checkpoint(path)
    for path in (run / "renders").glob("*.png"):
        from PIL import Image

        Image.open(path).load()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """Uninterrupted runs, one per trainer configuration."""
    root = tmp_path_factory.mktemp("reference")
    runs = {}
    for name, argv in (("nerf", NERF), ("ngp", NGP), ("avatar", AVATAR)):
        runs[name] = root / name
        _cli([*argv, "--out", str(runs[name])])
    return runs


CRASHES = [
    pytest.param("nerf", ("step", 7), 4, id="nerf-inside-step-7"),
    pytest.param("nerf", ("checkpoint", 2), 4, id="nerf-writing-checkpoint-8"),
    pytest.param("nerf", ("eval", 2), 4, id="nerf-evaluating-step-8"),
    pytest.param("nerf", ("render", 3), 8, id="nerf-writing-render-12"),
    pytest.param("ngp", ("checkpoint", 2), 4, id="ngp-writing-checkpoint-8"),
    pytest.param("avatar", ("step", 6), 4, id="avatar-inside-step-6"),
    pytest.param("avatar", ("eval", 3), 4, id="avatar-evaluating-step-8"),
]


@pytest.mark.parametrize("trainer, fault, resumes_from", CRASHES)
def test_sigkill_then_resume_matches_an_uninterrupted_run(tmp_path, reference, trainer, fault,
                                                          resumes_from):
    argv = {"nerf": NERF, "ngp": NGP, "avatar": AVATAR}[trainer]
    run = tmp_path / "run"
    killed = _cli([*argv, "--out", str(run)], fault=fault)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    _assert_complete(run)
    steps = [int(p.stem.split("_")[1]) for p in list_checkpoints(run / "checkpoints")]
    assert steps and steps[-1] == resumes_from
    if fault[0] == "checkpoint":  # the half-written file exists, but only under a temp name
        assert list((run / "checkpoints").glob(".step_*.pt.tmp"))
    _cli(["train", "--out", str(run), "--resume"])
    assert not list((run / "checkpoints").glob("*.tmp"))
    _assert_complete(run)
    assert _metrics(run) == _metrics(reference[trainer])
    _assert_same_weights(_weights(run), _weights(reference[trainer]))


def test_sigkill_at_a_random_instant(tmp_path):
    """A real `kill -9` from outside, at a random moment after the first checkpoint."""
    argv = [*NERF, "--steps", "60", "--checkpoint-every", "2"]
    _cli([*argv, "--out", str(tmp_path / "straight")])
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(HERE.parent), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "nerf_edu.cli", *argv, "--out", str(run)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not list_checkpoints(run / "checkpoints") and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(random.Random(os.getpid()).uniform(0.0, 0.3))
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=60) == -signal.SIGKILL, "the run ended before the kill"
    _assert_complete(run)
    assert len(list_checkpoints(run / "checkpoints")) >= 1
    _cli(["train", "--out", str(run), "--resume"])
    assert _metrics(run) == _metrics(tmp_path / "straight")
    _assert_same_weights(_weights(run), _weights(tmp_path / "straight"))


# --------------------------------------------------------------------------------------------
# Damaged and foreign checkpoints: one line, nothing changed
# --------------------------------------------------------------------------------------------


def _snapshot(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _one_line_error(capsys, argv) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def _newest(run: Path) -> Path:
    return list_checkpoints(run / "checkpoints")[-1]


def _truncate(run, other):
    path = _newest(run)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _flip_bytes(run, other):
    """Up to 1 KiB flipped in the middle of the largest tensor's bytes (not in a zip header or
    the pickle, which the reader would refuse on its own)."""
    import struct
    import zipfile

    path = _newest(run)
    data = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        entry = max((e for e in archive.infolist() if "/data/" in e.filename),
                    key=lambda e: e.file_size)
    name_len, extra_len = struct.unpack("<HH", data[entry.header_offset + 26:
                                                    entry.header_offset + 30])
    start = entry.header_offset + 30 + name_len + extra_len
    n = min(1024, entry.file_size // 2)
    mid = start + (entry.file_size - n) // 2
    data[mid: mid + n] = bytes(b ^ 0xFF for b in data[mid: mid + n])
    path.write_bytes(bytes(data))


def _empty(run, other):
    _newest(run).write_bytes(b"")


def _text(run, other):
    _newest(run).write_text("not a checkpoint\n")


def _pickled_code(run, other):
    class Payload:  # unpickling it would run code: weights_only refuses
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"step": 99, "format": 2, "x": Payload()},
               run / "checkpoints" / "step_0000099.pt")


def _other_model(run, other):
    shutil.copy(_newest(other["ngp"]), run / "checkpoints" / "step_0000099.pt")


def _other_trainer(run, other):
    shutil.copy(_newest(other["avatar"]), run / "checkpoints" / "step_0000099.pt")


def _save_as_newest(run: Path, state: dict) -> None:
    """A valid checkpoint (right checksum) with the given contents, as step 99."""
    state = {k: v for k, v in state.items() if k not in ("step", "format", "digest")}
    save_checkpoint(run / "checkpoints", 99, state, keep=100)


def _other_config(run, other):
    state = load_checkpoint(_newest(run))
    config = json.loads(state["config"])
    state["config"] = json.dumps({**config, "seed": 5})
    _save_as_newest(run, state)


def _wrong_shapes(run, other):
    state = load_checkpoint(_newest(run))
    name = next(iter(state["modules"]["coarse"]))
    state["modules"]["coarse"][name] = torch.zeros(3, 3)
    _save_as_newest(run, state)


def _nan_weights(run, other):
    state = load_checkpoint(_newest(run))
    tensor = next(iter(state["modules"]["coarse"].values()))
    tensor.view(-1)[0] = float("nan")
    _save_as_newest(run, state)


def _bad_config_json(run, other):
    (run / "config.json").write_text('{"model": "nerf", ')


DAMAGE = [
    pytest.param(_truncate, "not a complete checkpoint (truncated", id="truncated"),
    pytest.param(_flip_bytes, "damaged checkpoint (its checksum does not match",
                 id="corrupted-bytes"),
    pytest.param(_empty, "empty file (a write that never finished)", id="empty-file"),
    pytest.param(_text, "not a complete checkpoint", id="text-file"),
    pytest.param(_pickled_code, "unpickling them could run code (refused)", id="pickled-code"),
    pytest.param(_other_model, "a checkpoint of a --model ngp run", id="other-model"),
    pytest.param(_other_trainer, "a checkpoint of an avatar run", id="other-trainer"),
    pytest.param(_other_config, "written with another config (seed: checkpoint 5, run 0)",
                 id="other-config"),
    pytest.param(_wrong_shapes, "does not fit this run's model", id="wrong-shapes"),
    pytest.param(_nan_weights, "holds NaN or inf", id="nan-weights"),
    pytest.param(_bad_config_json, "config.json: not valid JSON", id="config-json"),
]


@pytest.mark.parametrize("damage, needle", DAMAGE)
@pytest.mark.parametrize("command", ["resume", "eval", "render"])
def test_damaged_or_foreign_checkpoint_is_one_line_and_changes_nothing(
        tmp_path, capsys, reference, damage, needle, command):
    run = tmp_path / "run"
    shutil.copytree(reference["nerf"], run)
    damage(run, reference)
    before = _snapshot(run)
    argv = {"resume": ["train", "--out", str(run), "--resume", "--steps", "16"],
            "eval": ["eval", str(run), "--device", "cpu"],
            "render": ["render", str(run), "--device", "cpu"]}[command]
    err = _one_line_error(capsys, argv)
    assert needle in err, err
    assert str(run) in err
    assert _snapshot(run) == before


def test_resume_with_a_different_model_option_changes_nothing(tmp_path, capsys, reference):
    run = tmp_path / "run"
    shutil.copytree(reference["nerf"], run)
    before = _snapshot(run)
    err = _one_line_error(capsys, ["train", "--out", str(run), "--resume", "--width", "32"])
    assert "resume with a different config (width: run has 16, asked 32)" in err
    assert _snapshot(run) == before


def test_a_second_trainer_on_the_same_folder_is_refused(tmp_path, capsys, reference):
    run = tmp_path / "run"
    shutil.copytree(reference["nerf"], run)
    with lock_run_dir(run, TrainError):
        err = _one_line_error(capsys, ["train", "--out", str(run), "--resume", "--steps", "14"])
    assert "another process is training into this folder" in err
    assert _metrics(run) == _metrics(reference["nerf"])


# --------------------------------------------------------------------------------------------
# Determinism, NaN, out of memory (in process)
# --------------------------------------------------------------------------------------------


def _config(**kw) -> TrainConfig:
    base = dict(scene="sphere", scene_size=12, width=16, depth=2, n_coarse=8, n_fine=8,
                batch_rays=64, eval_views=1, steps=8, eval_every=4, checkpoint_every=4,
                device="cpu")
    return TrainConfig(**{**base, **kw})


@pytest.mark.parametrize("model", ["nerf", "ngp", "voxel"])
def test_runs_are_deterministic_for_a_seed(model):
    extra = {} if model == "nerf" else {"field": {"encoding": {"log2_hashmap_size": 10}}
                                        if model == "ngp" else {"encoding": {"resolution": 16}}}
    runs = [train(_config(model=model, seed=s, **extra), show_progress=False) for s in (3, 3, 4)]
    psnrs = [[r["psnr"] for r in run.history] for run in runs]
    assert psnrs[0] == psnrs[1] and psnrs[0] != psnrs[2]
    for name, module in runs[0].fields.items():
        if module is not None:
            other = runs[1].fields[name].state_dict()
            assert all(torch.equal(v, other[k]) for k, v in module.state_dict().items())


def _poison(monkeypatch, model: str, when, kind: str = "loss"):
    """Make the model's training render non-finite at the steps where ``when(call)`` holds:
    ``loss``: the predictions are NaN; ``grad``: finite predictions with a NaN gradient."""
    spec = REGISTRY[model]
    real = spec.render_batch
    calls = {"n": 0}

    class NanGrad(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            return x.clone()

        @staticmethod
        def backward(ctx, g):
            return torch.full_like(g, float("nan"))

    def render_batch(*args, **kwargs):
        out = real(*args, **kwargs)
        calls["n"] += 1
        if when(calls["n"]):
            first = out.predictions[0] * float("nan") if kind == "loss" else \
                NanGrad.apply(out.predictions[0])
            out = out._replace(predictions=(first, *out.predictions[1:]))
        return out

    monkeypatch.setattr(spec, "render_batch", render_batch)
    return calls


def test_nan_loss_stops_cleanly_with_the_last_good_checkpoint(tmp_path, monkeypatch):
    _poison(monkeypatch, "nerf", lambda n: n >= 6)
    run = tmp_path / "run"
    lines = []
    with pytest.raises(TrainError) as err:
        train(_config(), out=run, show_progress=False, log=lines.append)
    message = str(err.value)
    assert message.startswith("step 8: loss is nan in 3 steps in a row; stopped")
    assert "step_0000004.pt" in message and "lower --lr" in message
    assert [line for line in lines if "update skipped" in line] == [
        "step 6: loss is nan; update skipped (no NaN reaches the weights)",
        "step 7: loss is nan; update skipped (no NaN reaches the weights)"]
    assert [p.name for p in list_checkpoints(run / "checkpoints")] == ["step_0000004.pt"]
    state = load_checkpoint(run / "checkpoints" / "step_0000004.pt")
    assert all(torch.isfinite(t).all() for m in state["modules"].values() for t in m.values())
    # the advice works: resuming with a lower learning rate is allowed
    monkeypatch.undo()
    result = train(_config(lr=1e-4), out=run, resume=True, show_progress=False)
    assert result.final["step"] == 8


@pytest.mark.parametrize("kind", ["loss", "grad"])
def test_one_bad_step_is_skipped_and_never_reaches_the_weights(monkeypatch, kind):
    _poison(monkeypatch, "nerf", lambda n: n == 3, kind)
    lines = []
    result = train(_config(), show_progress=False, log=lines.append)
    reason = "loss is nan" if kind == "loss" else "the gradient is not finite (NaN or inf)"
    assert f"step 3: {reason}; update skipped (no NaN reaches the weights)" in lines
    assert result.final["skipped_steps"] == 1 and result.final["step"] == 8
    for module in result.fields.values():
        assert all(torch.isfinite(p).all() for p in module.parameters())


def _out_of_memory_above(monkeypatch, model: str, max_rays: int | None):
    spec = REGISTRY[model]
    real = spec.render_batch

    def render_batch(config, fields, origins, *args, **kwargs):
        if max_rays is None or origins.shape[0] > max_rays:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return real(config, fields, origins, *args, **kwargs)

    monkeypatch.setattr(spec, "render_batch", render_batch)


def test_out_of_memory_halves_the_batch_and_goes_on(monkeypatch):
    _out_of_memory_above(monkeypatch, "nerf", 20)
    lines = []
    result = train(_config(), show_progress=False, log=lines.append)
    assert lines[:2] == ["step 1: out of memory; retrying with --batch-rays 32",
                         "step 1: out of memory; retrying with --batch-rays 16"]
    assert result.final["batch_rays"] == 16 and result.final["step"] == 8


@pytest.mark.skipif(not sys.platform.startswith("linux") or torch.version.cuda is not None,
                    reason="RLIMIT_AS caps the address space only on Linux; CUDA builds map "
                           "large virtual areas at start-up")
def test_a_real_out_of_memory_lowers_the_batch(tmp_path):
    """Not simulated: the address space is capped 1 GiB above start-up, and one step of 65536
    rays × 64 samples through a 64-wide MLP needs several GiB."""
    run = tmp_path / "run"
    argv = [*NERF, "--width", "64", "--n-coarse", "64", "--n-fine", "0", "--batch-rays", "65536",
            "--steps", "2", "--eval-every", "2", "--out", str(run)]
    proc = _cli(argv, fault=("memory", 1024))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "step 1: out of memory; retrying with --batch-rays 32768" in proc.stdout
    (final,) = json.loads((run / "metrics.json").read_text())["records"]
    assert 16 <= final["batch_rays"] < 65536 and final["step"] == 2


def test_out_of_memory_at_the_smallest_batch_stops_cleanly(tmp_path, monkeypatch):
    run = tmp_path / "run"
    train(_config(steps=4), out=run, show_progress=False)
    before = _snapshot(run / "checkpoints")
    _out_of_memory_above(monkeypatch, "nerf", None)
    with pytest.raises(TrainError) as err:
        train(_config(steps=8), out=run, resume=True, show_progress=False)
    assert str(err.value).startswith("step 5: out of memory even with 16 rays per batch; "
                                     "stopped (last good checkpoint: ")
    assert _snapshot(run / "checkpoints") == before


def test_nan_in_the_avatar_trainer_stops_cleanly(tmp_path, monkeypatch):
    import nerf_edu.avatar.train as avatar_train
    from nerf_edu.avatar.train import AvatarConfig, AvatarError, train_avatar

    real = avatar_train.render_samples
    calls = {"n": 0}

    def render_samples(*args):
        out = real(*args)
        if not torch.is_grad_enabled():  # evaluation
            return out
        calls["n"] += 1
        return out._replace(rgb=out.rgb * float("nan")) if calls["n"] >= 5 else out

    monkeypatch.setattr(avatar_train, "render_samples", render_samples)
    config = AvatarConfig(scene_size=16, scene_frames=8, scene_test=2, steps=8, eval_every=4,
                          checkpoint_every=4, batch_rays=64, n_samples=12, workers=1,
                          device="cpu")
    with pytest.raises(AvatarError, match=r"^step 7: loss is nan in 3 steps in a row"):
        train_avatar(config, out=tmp_path / "run", show_progress=False)
    assert [p.name for p in list_checkpoints(tmp_path / "run" / "checkpoints")] == [
        "step_0000004.pt"]


@pytest.mark.parametrize("damage, needle", [
    pytest.param(_truncate, "not a complete checkpoint (truncated", id="truncated"),
    pytest.param(lambda run, other: shutil.copy(_newest(other["nerf"]), run / "checkpoints"
                                                / "step_0000099.pt"),
                 "a checkpoint of a NeRF / grid run (--model nerf), not of this AvatarConfig "
                 "run (--model avatar)", id="nerf-checkpoint"),
])
@pytest.mark.parametrize("command", ["resume", "eval"])
def test_avatar_run_with_a_damaged_or_foreign_checkpoint(tmp_path, capsys, reference, damage,
                                                         needle, command):
    run = tmp_path / "run"
    shutil.copytree(reference["avatar"], run)
    damage(run, reference)
    before = _snapshot(run)
    argv = ["train", "--out", str(run), "--resume", "--steps", "12"] if command == "resume" \
        else ["eval", str(run), "--device", "cpu"]
    assert needle in _one_line_error(capsys, argv)
    assert _snapshot(run) == before


def test_out_of_memory_outside_a_step_is_one_line(tmp_path, capsys, reference, monkeypatch):
    import nerf_edu.train.trainer as trainer

    def evaluate(*args, **kwargs):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:118] DefaultCPUAllocator: can't "
                           "allocate memory: you tried to allocate 68719476736 bytes.")

    run = tmp_path / "run"
    shutil.copytree(reference["nerf"], run)
    before = _snapshot(run)
    monkeypatch.setattr(trainer, "evaluate", evaluate)
    err = _one_line_error(capsys, ["eval", str(run), "--device", "cpu"])
    assert err.startswith("nerf-edu: error: out of memory ([enforce fail")
    assert _snapshot(run) == before


def test_a_run_written_meanwhile_is_not_overwritten(tmp_path, monkeypatch):
    """Two `train --out RUN` started together: the one that locks second finds the other's
    config.json and stops instead of overwriting it."""
    import nerf_edu.train.trainer as trainer

    run = tmp_path / "run"
    real_load = trainer.load_dataset

    def load_dataset(config):  # meanwhile, another process creates a run in the folder
        run.mkdir()
        (run / "config.json").write_text('{"theirs": true}\n')
        return real_load(config)

    monkeypatch.setattr(trainer, "load_dataset", load_dataset)
    with pytest.raises(TrainError, match="already holds a run"):
        train(_config(), out=run, show_progress=False)
    assert (run / "config.json").read_text() == '{"theirs": true}\n'
