"""Trainer v1: PSNR rises on the built-in scene; checkpoint → resume is bit-identical; config
round trip; checkpoints are atomic and refuse damaged files with one line."""

from __future__ import annotations

import json

import pytest
import torch

from nerf_edu.data import load_transforms, write_scene
from nerf_edu.train import (
    CheckpointError,
    TrainConfig,
    TrainError,
    Training,
    evaluate_run,
    latest_checkpoint,
    load_checkpoint,
    render_run,
    save_checkpoint,
    train,
)

TINY = dict(width=32, depth=4, n_frequencies=4, sh_degree=2, n_coarse=8, n_fine=16,
            batch_rays=128, eval_views=1, chunk_rays=2048, device="cpu")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = write_scene("sphere", tmp_path_factory.mktemp("scene") / "sphere", size=20,
                       n_train=12, n_val=2, n_test=2)
    return load_transforms(root)


def test_psnr_rises_well_above_first_evaluation(scene):
    cfg = TrainConfig(steps=100, eval_every=20, **TINY)
    result = train(cfg, dataset=scene, show_progress=False)
    psnrs = [r["psnr"] for r in result.history]
    assert [r["step"] for r in result.history] == [20, 40, 60, 80, 100]
    assert psnrs[-1] > psnrs[0] + 4.0, psnrs
    assert psnrs[-1] > 15.0, psnrs
    for r in result.history:
        assert r["seconds"] > 0 and r["samples_per_second"] > 0 and 0 < r["ssim"] <= 1
        assert r["method"] == "nerf coarse 8 + fine 16"


def test_a_run_step_by_step_is_train(scene, tmp_path):
    """Training.steps() yields each step; train() is running them all; a run left after a few
    steps (its generator closed) releases the folder and resumes where it stood."""
    cfg = TrainConfig(steps=8, eval_every=4, checkpoint_every=4, **TINY)
    straight = train(cfg, dataset=scene, show_progress=False)
    run = Training(cfg, out=tmp_path / "run", dataset=scene)
    assert not (tmp_path / "run").exists()  # nothing written before the first step
    steps = run.steps()
    taken = [next(steps) for _ in range(5)]
    steps.close()  # the caller stops early: the lock is released, the checkpoint at 4 kept
    assert [s.step for s in taken] == [1, 2, 3, 4, 5] and not any(s.last for s in taken)
    assert [s.evaluation is not None for s in taken] == [False, False, False, True, False]
    assert all(s.rays == 128 and s.samples > 0 and s.seconds > 0 for s in taken)
    assert taken[3].evaluation["psnr"] == straight.history[0]["psnr"]
    again = Training(cfg, out=tmp_path / "run", resume=True, dataset=scene)
    assert again.step_count == 4
    rest = list(again.steps())
    assert [s.step for s in rest] == [5, 6, 7, 8] and rest[-1].last and again.finished
    assert [r["psnr"] for r in again.result().history] == [r["psnr"]
                                                          for r in straight.history]


def test_resume_is_bit_identical(scene, tmp_path):
    cfg = TrainConfig(steps=12, eval_every=6, checkpoint_every=6, keep_checkpoints=5, **TINY)
    straight = train(cfg, out=tmp_path / "a", dataset=scene, show_progress=False)
    train(cfg, out=tmp_path / "b", dataset=scene, show_progress=False, until=6)  # "crash"
    resumed = train(cfg, out=tmp_path / "b", resume=True, dataset=scene, show_progress=False)
    for name in ("coarse", "fine"):
        a, b = straight.fields[name].state_dict(), resumed.fields[name].state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a)
    assert [r["psnr"] for r in straight.history] == [r["psnr"] for r in resumed.history]
    sa = load_checkpoint(latest_checkpoint(tmp_path / "a" / "checkpoints"))
    sb = load_checkpoint(latest_checkpoint(tmp_path / "b" / "checkpoints"))
    assert torch.equal(sa["generator"], sb["generator"]) and sa["step"] == sb["step"] == 12
    # the run folder holds what the trainer's docstring lists
    metrics = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert [r["step"] for r in metrics["records"]] == [6, 12]
    assert TrainConfig.from_json(tmp_path / "b" / "config.json") == cfg
    assert sorted(p.name for p in (tmp_path / "b" / "renders").iterdir()) == [
        "step_0000006.png", "step_0000012.png"]


def test_eval_and_render_run(scene, tmp_path):
    cfg = TrainConfig(steps=4, eval_every=4, checkpoint_every=4, **TINY)
    train(cfg, out=tmp_path / "r", dataset=scene, show_progress=False)
    rec = evaluate_run(tmp_path / "r", dataset=scene, device="cpu")
    assert rec["split"] == "test" and rec["views"] == 2 and rec["step"] == 4
    records = json.loads((tmp_path / "r" / "metrics.json").read_text())["records"]
    assert records[-1]["split"] == "test"
    paths = render_run(tmp_path / "r", dataset=scene, device="cpu")
    assert [p.name for p in paths] == ["test_000.png", "test_001.png"]


def test_run_folder_rules(scene, tmp_path):
    cfg = TrainConfig(steps=2, eval_every=2, **TINY)
    train(cfg, out=tmp_path / "r", dataset=scene, show_progress=False)
    with pytest.raises(TrainError, match="already holds a run"):
        train(cfg, out=tmp_path / "r", dataset=scene, show_progress=False)
    other = TrainConfig.from_dict({**cfg.to_dict(), "width": 16})
    with pytest.raises(TrainError, match="width: run has 32, asked 16"):
        train(other, out=tmp_path / "r", resume=True, dataset=scene, show_progress=False)
    with pytest.raises(TrainError, match="no config.json to resume"):
        train(cfg, out=tmp_path / "new", resume=True, dataset=scene, show_progress=False)


def test_config_round_trip_and_validation():
    cfg = TrainConfig(steps=7, n_fine=0, field={"mlp": {"width": 8, "depth": 2, "skips": []}})
    assert TrainConfig.from_json(cfg.to_json()) == cfg
    assert "steps=7" in str(cfg)
    with pytest.raises(ValueError, match="steps: must be a positive integer"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="model: 'siren' is not available"):
        TrainConfig(model="siren")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['stepz'\]"):
        TrainConfig.from_dict({"stepz": 3})


def test_checkpoint_atomic_and_damaged(tmp_path):
    state = {"w": torch.arange(4.0)}
    path = save_checkpoint(tmp_path, 3, state, keep=2)
    save_checkpoint(tmp_path, 5, state, keep=2)
    save_checkpoint(tmp_path, 9, state, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step_0000005.pt", "step_0000009.pt"]
    assert not path.exists()
    assert torch.equal(load_checkpoint(tmp_path / "step_0000009.pt")["w"], state["w"])
    (tmp_path / "step_0000009.pt").write_bytes(b"\x00" * 10)
    with pytest.raises(CheckpointError, match="step_0000009.pt: not a complete checkpoint") as info:
        load_checkpoint(tmp_path / "step_0000009.pt")
    assert "\n" not in str(info.value)
